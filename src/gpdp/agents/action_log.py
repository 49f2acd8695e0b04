"""SAC's action log: every action a run took, in order, kept in append-only chunks in the run folder.

Replaying the log rebuilds a run's replay buffer exactly (`gpdp.agents.sac.replay_action_log`), so the log,
`state.msgpack` and `loop.json` are all a run needs to resume on another checkout. The log is stored as

- `actions/chunk-000000.npz`, `actions/chunk-000001.npz`, ...: `chunk_steps` (50,000) steps each, written once,
  when the run has taken all of a chunk's steps, and never rewritten;
- `actions/partial.npz`: the steps since the last full chunk, rewritten at every checkpoint (at most
  `chunk_steps` x action_dim float32).

`loop.json` names every file with its sha256 (entry `action_log`), and reading checks them. So a run committed
to git at each stop adds each step's actions to the history once, plus one small partial file per stop, instead
of another copy of the whole log. Each file is an .npz with one float32 array `actions`, written with a fixed
zip timestamp: the same actions give the same bytes. A run folder of an older gpdp holds the whole log in one
`actions.npz`; it is read as such, and the first checkpoint after it writes the chunks, then removes it.
"""

from __future__ import annotations

import hashlib
import io
import zipfile
from pathlib import Path

import numpy as np

from gpdp.checkpoint import atomic_write_bytes
from gpdp.errors import CheckpointError, GPDPError

CHUNK_STEPS = 50_000
FOLDER = "actions"
PARTIAL = f"{FOLDER}/partial.npz"
LEGACY = "actions.npz"  # the whole log in one file, rewritten at each checkpoint (gpdp before the chunks)
_ZIP_TIME = (1980, 1, 1, 0, 0, 0)  # the earliest time a zip entry can hold: no clock in the bytes


def chunk_file(index: int) -> str:
    """The path of full chunk `index` inside the run folder."""
    return f"{FOLDER}/chunk-{index:06d}.npz"


def npz_bytes(actions: np.ndarray) -> bytes:
    """The .npz file holding `actions` (float32) as its one array `actions`, the same bytes for the same array:
    what `np.savez_compressed` writes, with a fixed timestamp and file mode instead of the clock's."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as z:
        info = zipfile.ZipInfo("actions.npy", date_time=_ZIP_TIME)
        info.compress_type = zipfile.ZIP_DEFLATED
        info.create_system = 3  # unix, on every platform
        info.external_attr = 0o644 << 16
        with z.open(info, "w", force_zip64=True) as f:
            np.lib.format.write_array(f, np.ascontiguousarray(actions, np.float32), allow_pickle=False)
    return buf.getvalue()


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _parse(data: bytes, path: Path) -> np.ndarray:
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            return z["actions"]
    except (ValueError, OSError, KeyError, zipfile.BadZipFile, EOFError) as exc:
        raise CheckpointError(f"cannot read action log {path}: {type(exc).__name__}") from None


def _check_shape(actions: np.ndarray, path: Path, steps: int, action_dim: int, what: str) -> np.ndarray:
    if actions.shape != (steps, action_dim) or actions.dtype != np.float32:
        raise CheckpointError(f"action log {path} holds {actions.shape} {actions.dtype}, but {what} has {steps} "
                              f"steps of {action_dim} action dimensions (float32)")
    return actions


def read_legacy(path: Path, steps: int, action_dim: int) -> np.ndarray:
    """The whole log from one `actions.npz` (the form before the chunks), checked against the checkpoint."""
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        raise CheckpointError(f"action log not found: {path}") from None
    except OSError as exc:
        raise CheckpointError(f"cannot read action log {path}: {exc.strerror or exc}") from None
    return _check_shape(_parse(data, path), path, steps, action_dim, f"the checkpoint at step {steps}")


def read_chunked(out: Path, entry: dict, steps: int, action_dim: int) -> np.ndarray:
    """The first `steps` actions from the chunks that `entry` (loop.json's `action_log`) names, each file checked
    against its sha256."""
    out = Path(out)
    try:
        size, chunks, partial = int(entry["chunk_steps"]), list(entry["chunks"]), dict(entry["partial"])
        names = [(c["file"], c["sha256"]) for c in [*chunks, partial]]
        total, rest = int(entry["steps"]), int(partial["steps"])
    except (KeyError, TypeError, ValueError):
        raise CheckpointError(f"{out}/loop.json: its action_log entry is incomplete (corrupt checkpoint?)") from None
    if size < 1 or total != steps or len(chunks) != steps // size or rest != steps % size:
        raise CheckpointError(f"{out}/loop.json: its action log ({len(chunks)} chunks of {size} steps + {rest}) "
                              f"does not hold the checkpoint's {steps} steps")
    parts = []
    for (name, digest), n in zip(names, [size] * len(chunks) + [steps % size], strict=True):
        path = out / name
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            raise CheckpointError(f"action log file {path} is missing (loop.json names it); the run cannot be "
                                  "resumed exactly without it") from None
        except OSError as exc:
            raise CheckpointError(f"cannot read action log {path}: {exc.strerror or exc}") from None
        if sha256(data) != digest:
            raise CheckpointError(f"action log file {path} differs from the one checkpointed (its sha256 is not "
                                  "the one in loop.json: corrupt, or from another checkpoint)")
        parts.append(_check_shape(_parse(data, path), path, n, action_dim, f"{out}/loop.json"))
    return np.concatenate(parts)  # the partial chunk is always there, if empty


class ActionLog:
    """Every action of a run in order (`actions[:step]`) and its files in the run folder `out`."""

    def __init__(self, out: str | Path, action_dim: int, capacity: int, chunk_steps: int = CHUNK_STEPS):
        if chunk_steps < 1:
            raise GPDPError(f"the action log's chunk size must be 1 step or more, got {chunk_steps}")
        self.out = Path(out)
        self.action_dim = action_dim
        self.chunk_steps = chunk_steps
        self.actions = np.zeros((capacity, action_dim), np.float32)
        self.chunks: list[dict] = []  # the full chunks on disk, as loop.json names them
        self.complete = True  # False: the first actions are unknown (a run checkpointed before the log existed)

    def load(self, meta: dict, steps: int) -> bool:
        """Read the log of the checkpoint `meta` (loop.json) at `steps` steps: the chunks it names or an older
        gpdp's `actions.npz`. False when there is neither."""
        if steps > len(self.actions):  # resumed with a smaller total_steps: nothing more is trained
            self.actions = np.concatenate([self.actions, np.zeros((steps - len(self.actions), self.action_dim),
                                                                  np.float32)])
        entry = meta.get("action_log")
        if entry is not None:
            self.actions[:steps] = read_chunked(self.out, entry, steps, self.action_dim)
            self.chunk_steps = int(entry["chunk_steps"])  # a run keeps its chunk size
            self.chunks = [dict(c) for c in entry["chunks"]]
            return True
        if (self.out / LEGACY).exists():
            self.actions[:steps] = read_legacy(self.out / LEGACY, steps, self.action_dim)
            return True
        return False

    def save(self, steps: int) -> dict | None:
        """Write the full chunks not yet on disk and the partial chunk of the first `steps` actions; returns the
        entry for loop.json (None where the log is not complete: nothing is written)."""
        if not self.complete:
            return None
        size = self.chunk_steps
        for i in range(len(self.chunks), steps // size):
            data = npz_bytes(self.actions[i * size:(i + 1) * size])
            atomic_write_bytes(self.out / chunk_file(i), data)
            self.chunks.append({"file": chunk_file(i), "sha256": sha256(data)})
        data = npz_bytes(self.actions[len(self.chunks) * size:steps])
        atomic_write_bytes(self.out / PARTIAL, data)
        return {"chunk_steps": size, "steps": steps, "chunks": [dict(c) for c in self.chunks],
                "partial": {"file": PARTIAL, "steps": steps % size, "sha256": sha256(data)}}

    def remove_legacy(self) -> None:
        """Remove an older gpdp's `actions.npz`: call it once loop.json names the chunks that replace it."""
        (self.out / LEGACY).unlink(missing_ok=True)
