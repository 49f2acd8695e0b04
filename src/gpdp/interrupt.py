"""Stopping a long job without losing its work: SIGINT (Ctrl-C) and SIGTERM (`timeout`, a scheduler, a cluster's
cancel) are handled alike.

While a long step runs (`train_sac`, `train_gpdp`, `train_dql`, `collect_dataset`, a sweep step) it holds a
`GracefulStop`. The first SIGINT or SIGTERM only records the signal; the step finishes its current unit of work
(a dispatch of updates, a SAC episode, a dataset episode), writes its checkpoint and raises `Interrupted`, which
names the step reached and how to resume. The command line prints that message on one line and exits with
128 + the signal number (130 for SIGINT, 143 for SIGTERM), the shell's convention for a process a signal ended.

A second SIGINT aborts at once (`KeyboardInterrupt`): what was computed since the last checkpoint is lost, and the
command line says so. A second SIGTERM does not abort: `gpdp sweep --jobs` forwards SIGTERM to steps that may
already have had the terminal's SIGINT.
"""

from __future__ import annotations

import signal
import sys
import threading

from gpdp.errors import GPDPError

HANDLED = (signal.SIGINT, signal.SIGTERM)


def signal_name(signum: int) -> str:
    try:
        return signal.Signals(signum).name
    except ValueError:
        return f"signal {signum}"


class Interrupted(GPDPError):
    """A long step stopped by SIGINT or SIGTERM after keeping its checkpoint. `step` is how far it got, `total`
    what it was asked for, `out` where the checkpoint is, `signum` the signal; `exit_code` is 128 + signum."""

    def __init__(self, what: str, step: int, total: int, out, signum: int, resume: str | None = None,
                 kept: bool = True):
        self.what, self.step, self.total, self.out, self.signum = what, int(step), int(total), out, int(signum)
        self.exit_code = 128 + self.signum
        where = (f"its checkpoint is kept in {out}" if kept else
                 "nothing was written" + (f" to {out}" if out is not None else ""))
        hint = resume or "resume with resume=True (API) or --resume (command line)"
        super().__init__(f"{what} interrupted by {signal_name(signum)} at {self.step:,} of {self.total:,}; "
                         f"{where}; {hint}")


class GracefulStop:
    """Context manager: while active, the first SIGINT / SIGTERM sets `signum` instead of ending the process.

    Handlers can only be installed from the main thread; elsewhere (a thread pool) the context does nothing and
    the signals keep their usual effect. Nested contexts share the outermost one's state.
    """

    _active: GracefulStop | None = None

    def __init__(self, what: str = "the job"):
        self.what = what
        self.signum: int | None = None
        self._old: dict[int, object] = {}
        self._outer: GracefulStop | None = None

    @property
    def requested(self) -> bool:
        return (self._outer or self).signum is not None

    @property
    def first_signal(self) -> int | None:
        return (self._outer or self).signum

    def _handle(self, signum, frame):
        if self.signum is None:
            self.signum = signum
            print(f"gpdp: {signal_name(signum)} received: stopping {self.what} at its next checkpoint"
                  + (" (Ctrl-C again aborts at once and loses the work since the last checkpoint)"
                     if signum == signal.SIGINT else ""), file=sys.stderr, flush=True)
            return
        if signum == signal.SIGINT:
            raise KeyboardInterrupt  # the second Ctrl-C: abort now

    def __enter__(self) -> GracefulStop:
        if GracefulStop._active is not None:
            self._outer = GracefulStop._active
            return self
        if threading.current_thread() is not threading.main_thread():
            return self
        for s in HANDLED:
            if signal.getsignal(s) is signal.SIG_IGN:  # `nohup` / a background job: the caller asked not to hear it
                continue
            self._old[s] = signal.signal(s, self._handle)
        GracefulStop._active = self
        return self

    def __exit__(self, *exc) -> None:
        if self._outer is not None or not self._old:
            return
        for s, old in self._old.items():
            signal.signal(s, old)
        self._old = {}
        GracefulStop._active = None
