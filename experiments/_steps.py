"""Runs `gpdp` commands one after another in this process, for the scripts in experiments/: a helper module, not
a script (the leading underscore keeps it out of the scripts that the docs tests call with --help).

`Steps(stop)` runs each command through `gpdp.cli.run_command`, as `gpdp sweep` runs its own steps, under one
`gpdp.interrupt.GracefulStop`: SIGINT / SIGTERM during a training run stops it at its next checkpoint
(gpdp.Interrupted); between two commands it starts no further one (`Stopped`). `failed(script, exc)` prints
the message for either, or for a GPDPError, and returns the script's exit status.
"""

from __future__ import annotations

import sys

from gpdp.errors import GPDPError
from gpdp.interrupt import GracefulStop, Interrupted, signal_name


class Stopped(Exception):
    """A signal arrived between two commands: what is done is kept. args[0] is the signal's number."""


class Steps:
    def __init__(self, stop: GracefulStop):
        self.stop = stop

    def __call__(self, args: list[str]) -> None:
        if self.stop.requested:
            raise Stopped(self.stop.first_signal)
        from gpdp.cli import run_command

        print("+ gpdp " + " ".join(args), flush=True)
        rc = run_command(args)
        if rc:
            raise GPDPError(f"`gpdp {args[0]} {args[1]}` exited with status {rc}")


def failed(script: str, exc: Exception) -> int:
    """The message on stderr and the exit status for an interruption (Interrupted, Stopped) or a GPDPError."""
    if isinstance(exc, Interrupted):
        print(f"{script}: interrupted: {exc}", file=sys.stderr)
        return exc.exit_code
    if isinstance(exc, Stopped):
        print(f"{script}: interrupted by {signal_name(exc.args[0])} between two steps; what is done is kept: run the "
              "same command again to go on", file=sys.stderr)
        return 128 + exc.args[0]
    print(f"{script}: error: {exc}", file=sys.stderr)
    return 2
