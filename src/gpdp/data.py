"""OfflineDataset: named transition arrays with episode boundaries, validation, I/O, Minari interop.

Layout: flat arrays over transitions, `observations (n, obs_dim)`, `actions (n, action_dim)`,
`rewards (n,)`, `next_observations (n, obs_dim)`, `terminations (n,)`, `truncations (n,)`, and
optionally `sources (n,)` (an integer label per transition, named by `metadata["source_names"]`,
e.g. expert / medium). An episode ends at a transition that is terminated or truncated; trailing
transitions with neither form an incomplete last episode. Time-limit truncation is not termination.

On disk (`.npz`): the arrays plus `__metadata__`, a UTF-8 JSON document with `schema_version`,
`env_id`, `obs_dim`, `action_dim`, `action_low`, `action_high`, `made_by`, `seed` and free-form keys.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gpdp.checkpoint import _json_default
from gpdp.errors import DatasetError

SCHEMA_VERSION = 1
FIELDS = ("observations", "actions", "rewards", "next_observations", "terminations", "truncations")
OPTIONAL_FIELDS = ("sources",)
_METADATA_KEY = "__metadata__"
_ACTION_TOLERANCE = 1e-5


def npz_destination(path: str | os.PathLike, force: bool = False) -> Path:
    """Where `OfflineDataset.save` may write: a name ending in .npz (an `out.h5` held a zip archive that HDF5
    readers, Minari's among them, refuse) and no existing file unless `force`. `gpdp collect dataset` asks before
    it collects."""
    from gpdp.checkpoint import check_output

    if Path(path).suffix != ".npz":
        raise DatasetError(f"{os.fspath(path)!r}: a dataset file is a .npz archive and its name must end in .npz "
                           "(Minari's HDF5 format: minari:DATASET_ID)")
    return check_output(path, force)


def minari_destination(dataset_id: str, root: str | os.PathLike | None = None,
                       force: bool = False) -> tuple[Path, bool]:
    """Where `OfflineDataset.to_minari` would write `dataset_id` and whether Minari lists it there: a well-formed
    id (Minari makes the dataset's folder before it checks the id) and, unless `force`, no dataset or folder of a
    write that stopped half-way under it. `gpdp collect dataset --format minari` asks before it collects."""
    minari = _import_minari()
    from minari.dataset.minari_dataset import parse_dataset_id
    from minari.storage import get_dataset_path

    try:
        parse_dataset_id(dataset_id)
    except (ValueError, TypeError):  # TypeError: Minari 0.5 parses an id without -vN, then fails on it
        raise DatasetError(f"{dataset_id!r} is not a Minari dataset id: one of the form (namespace/)name-vN, "
                           "e.g. gpdp/walker2d-medium-expert-v0") from None
    with _minari_root(root):
        path = Path(get_dataset_path(dataset_id))
        listed = dataset_id in minari.list_local_datasets()
    if (listed or path.exists()) and not force:
        raise DatasetError(f"Minari dataset {dataset_id} already exists ({path}); pass --force to replace it")
    return path, listed


@dataclass(frozen=True)
class Episode:
    """A view of one episode: `start <= t < stop` in the flat arrays."""

    index: int
    start: int
    stop: int
    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_observations: np.ndarray
    terminated: bool
    truncated: bool

    def __len__(self) -> int:
        return self.stop - self.start

    @property
    def total_return(self) -> float:
        return float(np.sum(self.rewards, dtype=np.float64))


@dataclass
class OfflineDataset:
    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_observations: np.ndarray
    terminations: np.ndarray
    truncations: np.ndarray
    sources: np.ndarray | None = None
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        self.observations = np.asarray(self.observations)
        self.actions = np.asarray(self.actions)
        self.rewards = np.asarray(self.rewards)
        self.next_observations = np.asarray(self.next_observations)
        self.terminations = np.asarray(self.terminations)
        self.truncations = np.asarray(self.truncations)
        if self.sources is not None:
            self.sources = np.asarray(self.sources)
        self.validate()
        self._ends: np.ndarray | None = None

    # --- construction and checks -----------------------------------------------------------------

    @classmethod
    def from_arrays(cls, arrays: dict[str, Any], metadata: dict[str, Any] | None = None) -> OfflineDataset:
        missing = [k for k in FIELDS if k not in arrays]
        if missing:
            raise DatasetError(f"dataset is missing field(s) {', '.join(missing)}")
        return cls(**{k: arrays[k] for k in FIELDS}, sources=arrays.get("sources"),
                   metadata=dict(metadata or {}))

    def validate(self) -> None:
        """Check shapes, dtypes, finiteness, lengths and action bounds; raise DatasetError on the first problem."""
        n = len(self.rewards) if self.rewards.ndim >= 1 else None
        arrays = self.arrays()
        for name, arr in arrays.items():
            if arr.dtype == object or not (np.issubdtype(arr.dtype, np.number) or arr.dtype == np.bool_):
                raise DatasetError(f"field {name} has non-numeric dtype {arr.dtype}")
        for name in ("observations", "next_observations", "actions"):
            if arrays[name].ndim != 2:
                raise DatasetError(f"field {name} must be 2-D (transitions, dim), got shape {arrays[name].shape}")
        for name in ("rewards", "terminations", "truncations") + (("sources",) if self.sources is not None else ()):
            if arrays[name].ndim != 1:
                raise DatasetError(f"field {name} must be 1-D (transitions,), got shape {arrays[name].shape}")
        lengths = {name: len(arr) for name, arr in arrays.items()}
        if len(set(lengths.values())) != 1:
            desc = ", ".join(f"{k}={v}" for k, v in lengths.items())
            raise DatasetError(f"fields have different lengths: {desc}")
        n = lengths["rewards"]
        if n == 0:
            raise DatasetError("dataset is empty (0 transitions)")
        if self.observations.shape[1] != self.next_observations.shape[1]:
            raise DatasetError(f"observations have dim {self.observations.shape[1]} but next_observations "
                               f"{self.next_observations.shape[1]}")
        for name in ("observations", "actions", "rewards", "next_observations"):
            arr = arrays[name]
            with np.errstate(all="ignore"):
                finite = np.isfinite(arr)
            if not finite.all():
                bad = np.argwhere(~finite)[0]
                kind = "NaN" if np.isnan(arr[tuple(bad)]) else "infinite"
                raise DatasetError(f"field {name} has a {kind} value at transition {int(bad[0])}")
        for name in ("terminations", "truncations"):
            arr = arrays[name]
            if arr.dtype != np.bool_:
                if not np.isin(arr, (0, 1)).all():
                    raise DatasetError(f"field {name} must hold booleans (0/1)")
        self.terminations = self.terminations.astype(np.bool_)
        self.truncations = self.truncations.astype(np.bool_)
        md = self.metadata
        for key, dim in (("obs_dim", self.observations.shape[1]), ("action_dim", self.actions.shape[1])):
            if key in md and int(md[key]) != dim:
                raise DatasetError(f"metadata says {key}={md[key]} but the arrays have {dim}")
        md.setdefault("obs_dim", int(self.observations.shape[1]))
        md.setdefault("action_dim", int(self.actions.shape[1]))
        if "action_low" in md and "action_high" in md:
            lo = np.asarray(md["action_low"], dtype=np.float64)
            hi = np.asarray(md["action_high"], dtype=np.float64)
            if lo.shape not in ((), (self.actions.shape[1],)) or hi.shape != lo.shape:
                raise DatasetError(f"metadata action bounds have shape {lo.shape}, expected ({self.actions.shape[1]},)")
            lo = np.broadcast_to(lo, (self.actions.shape[1],))
            hi = np.broadcast_to(hi, (self.actions.shape[1],))
            outside = (self.actions < lo - _ACTION_TOLERANCE) | (self.actions > hi + _ACTION_TOLERANCE)
            if outside.any():
                t, j = np.argwhere(outside)[0]
                raise DatasetError(f"action {self.actions[t, j]:.6g} at transition {t}, dimension {j} is outside "
                                   f"the action space [{lo[j]:.6g}, {hi[j]:.6g}]")

    def check_env(self, obs_dim: int, action_dim: int, env_id: str = "the environment") -> None:
        """Raise DatasetError if the dataset's dimensions do not match an environment's."""
        if self.observations.shape[1] != obs_dim:
            raise DatasetError(f"dataset observations have dim {self.observations.shape[1]} but {env_id} "
                               f"expects {obs_dim}")
        if self.actions.shape[1] != action_dim:
            raise DatasetError(f"dataset actions have dim {self.actions.shape[1]} but {env_id} expects {action_dim}")

    def arrays(self) -> dict[str, np.ndarray]:
        out = {k: getattr(self, k) for k in FIELDS}
        if self.sources is not None:
            out["sources"] = self.sources
        return out

    # --- episodes ----------------------------------------------------------------------------------

    def __len__(self) -> int:
        return len(self.rewards)

    @property
    def episode_ends(self) -> np.ndarray:
        """Exclusive end index of every episode, shape (num_episodes,)."""
        if self._ends is None:
            done = np.flatnonzero(self.terminations | self.truncations) + 1
            if len(done) == 0 or done[-1] != len(self):
                done = np.append(done, len(self))
            self._ends = done.astype(np.int64)
        return self._ends

    @property
    def episode_starts(self) -> np.ndarray:
        return np.concatenate([[0], self.episode_ends[:-1]]).astype(np.int64)

    @property
    def num_episodes(self) -> int:
        return len(self.episode_ends)

    def episode(self, i: int) -> Episode:
        start, stop = int(self.episode_starts[i]), int(self.episode_ends[i])
        return Episode(i, start, stop, self.observations[start:stop], self.actions[start:stop],
                       self.rewards[start:stop], self.next_observations[start:stop],
                       bool(self.terminations[stop - 1]), bool(self.truncations[stop - 1]))

    def episodes(self) -> Iterator[Episode]:
        for i in range(self.num_episodes):
            yield self.episode(i)

    def episode_returns(self) -> np.ndarray:
        """Undiscounted return of every episode, float64, shape (num_episodes,)."""
        csum = np.concatenate([[0.0], np.cumsum(self.rewards, dtype=np.float64)])
        return csum[self.episode_ends] - csum[self.episode_starts]

    def episode_lengths(self) -> np.ndarray:
        return self.episode_ends - self.episode_starts

    def best_episode(self) -> Episode:
        """The episode with the highest return (the first one on ties): GPDP's guidance trajectory."""
        return self.best_episodes(1)[0]

    def best_episodes(self, k: int) -> list[Episode]:
        """The k highest-return episodes, best first (ties: the earlier episode first)."""
        if not 1 <= k <= self.num_episodes:
            raise DatasetError(f"asked for the {k} best episodes of a dataset with {self.num_episodes}")
        return [self.episode(int(i)) for i in np.argsort(-self.episode_returns(), kind="stable")[:k]]

    def episode_sources(self) -> np.ndarray | None:
        if self.sources is None:
            return None
        return self.sources[self.episode_starts]

    def split(self, validation_fraction: float, seed: int) -> tuple[OfflineDataset, OfflineDataset]:
        """Split by whole episodes (a random subset of episodes goes to validation)."""
        if not 0.0 < validation_fraction < 1.0:
            raise ValueError("validation_fraction must be in (0, 1)")
        if self.num_episodes < 2:
            raise DatasetError("cannot split a dataset with fewer than 2 episodes")
        rng = np.random.default_rng(seed)
        order = rng.permutation(self.num_episodes)
        n_val = min(max(1, int(round(validation_fraction * self.num_episodes))), self.num_episodes - 1)
        val_eps = np.sort(order[:n_val])
        train_eps = np.sort(order[n_val:])
        return self.select_episodes(train_eps), self.select_episodes(val_eps)

    def select_episodes(self, indices: np.ndarray) -> OfflineDataset:
        starts, ends = self.episode_starts[indices], self.episode_ends[indices]
        idx = np.concatenate([np.arange(s, e) for s, e in zip(starts, ends, strict=True)])
        arrays = {k: v[idx] for k, v in self.arrays().items()}
        # an incomplete episode moved before others would merge with its successor: close it
        arrays["truncations"] = arrays["truncations"].copy()
        pos = np.cumsum(ends - starts) - 1
        open_ = ~(arrays["terminations"][pos] | arrays["truncations"][pos])
        arrays["truncations"][pos[open_]] = True
        return OfflineDataset.from_arrays(arrays, dict(self.metadata))

    # --- identity ----------------------------------------------------------------------------------

    def content_hash(self) -> str:
        """SHA-256 over every array's name, dtype, shape and bytes (metadata excluded)."""
        h = hashlib.sha256()
        for name, arr in sorted(self.arrays().items()):
            arr = np.ascontiguousarray(arr)
            h.update(name.encode())
            h.update(str(arr.dtype).encode())
            h.update(str(arr.shape).encode())
            h.update(arr.tobytes())
        return h.hexdigest()

    # --- I/O -----------------------------------------------------------------------------------------

    def save(self, path: str | os.PathLike, force: bool = False) -> Path:
        """Write a compressed `.npz` atomically; refuse to overwrite an existing file unless `force`, and a name
        that does not end in .npz (an `out.h5` held a zip archive that HDF5 readers, Minari's among them, refuse)."""
        from gpdp.checkpoint import atomic_write

        path = npz_destination(path, force)
        meta = dict(self.metadata)
        meta["schema_version"] = SCHEMA_VERSION
        meta["content_hash"] = self.content_hash()
        payload = dict(self.arrays())
        payload[_METADATA_KEY] = np.frombuffer(json.dumps(meta, default=_json_default).encode(), dtype=np.uint8)
        atomic_write(path, lambda f: np.savez_compressed(f, **payload))
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> OfflineDataset:
        path = Path(path)
        if not path.exists():
            raise DatasetError(f"dataset file not found: {path}")
        if path.is_dir():
            raise DatasetError(f"{path} is a directory, not a dataset file")
        try:
            with np.load(path, allow_pickle=False) as z:
                names = set(z.files)
                missing = [k for k in FIELDS if k not in names]
                if missing:
                    raise DatasetError(f"dataset {path} is missing field(s) {', '.join(missing)}")
                arrays = {k: z[k] for k in FIELDS + OPTIONAL_FIELDS if k in names}
                raw_meta = z[_METADATA_KEY] if _METADATA_KEY in names else None
        except DatasetError:
            raise
        except PermissionError:
            raise DatasetError(f"cannot read dataset {path}: permission denied") from None
        except (zipfile.BadZipFile, EOFError, ValueError, OSError, KeyError) as exc:
            raise DatasetError(f"cannot read dataset {path}: truncated or not an .npz archive "
                               f"({type(exc).__name__})") from None
        meta: dict[str, Any] = {}
        if raw_meta is not None:
            try:
                meta = json.loads(raw_meta.tobytes().decode())
            except (UnicodeDecodeError, json.JSONDecodeError):
                raise DatasetError(f"dataset {path} has corrupt metadata") from None
            if not isinstance(meta, dict):
                raise DatasetError(f"dataset {path} has corrupt metadata (not a JSON object)")
        version = meta.get("schema_version", SCHEMA_VERSION)
        if not isinstance(version, int) or version > SCHEMA_VERSION:
            raise DatasetError(f"dataset {path} has schema version {version!r}, newer than this gpdp reads "
                               f"({SCHEMA_VERSION}); upgrade gpdp")
        try:
            return cls.from_arrays(arrays, meta)
        except DatasetError as exc:
            raise DatasetError(f"dataset {path}: {exc}") from None

    # --- Minari -----------------------------------------------------------------------------------

    def to_minari(self, dataset_id: str, root: str | os.PathLike | None = None, force: bool = False):
        """Write this dataset in Minari's local format, readable by `minari.load_dataset(dataset_id)`.

        `root` sets MINARI_DATASETS_PATH for the write (default: Minari's own, ~/.minari/datasets).
        Minari stores `T + 1` observations per episode, so within every episode `next_observations[t]`
        must equal `observations[t + 1]`.
        """
        minari = _import_minari()
        from minari.data_collector import EpisodeBuffer

        path, listed = minari_destination(dataset_id, root, force)  # before Minari makes the dataset's folder
        with _minari_root(root):
            if listed or path.exists():  # a folder Minari does not list: a write that stopped half-way
                if listed:
                    minari.delete_dataset(dataset_id)
                else:
                    shutil.rmtree(path)
            buffers = []
            for ep in self.episodes():
                if len(ep) > 1 and not np.array_equal(ep.next_observations[:-1], ep.observations[1:]):
                    raise DatasetError(f"episode {ep.index}: next_observations[t] != observations[t+1], "
                                       "cannot be stored in Minari's format")
                obs = np.concatenate([ep.observations, ep.next_observations[-1:]], axis=0)
                term = self.terminations[ep.start:ep.stop]
                trunc = self.truncations[ep.start:ep.stop].copy()
                if not (term[-1] or trunc[-1]):
                    trunc[-1] = True  # minari requires every episode to end
                buffers.append(EpisodeBuffer(id=ep.index, observations=obs, actions=ep.actions,
                                             rewards=ep.rewards, terminations=term, truncations=trunc,
                                             infos={"source": self.sources[ep.start:ep.stop]}
                                             if self.sources is not None else {}))
            import gymnasium as gym

            env_id = self.metadata.get("env_id")
            kwargs: dict[str, Any] = {}
            if env_id:
                kwargs["env"] = env_id
            else:
                obs_dim, act_dim = self.observations.shape[1], self.actions.shape[1]
                lo = np.asarray(self.metadata.get("action_low", -np.inf), dtype=np.float32)
                hi = np.asarray(self.metadata.get("action_high", np.inf), dtype=np.float32)
                kwargs["observation_space"] = gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float64)
                kwargs["action_space"] = gym.spaces.Box(np.broadcast_to(lo, (act_dim,)),
                                                        np.broadcast_to(hi, (act_dim,)), dtype=np.float32)
            desc = json.dumps({k: v for k, v in self.metadata.items() if k != "content_hash"}, default=_json_default)
            try:
                return minari.create_dataset_from_buffers(
                    dataset_id=dataset_id, buffer=buffers, algorithm_name=str(self.metadata.get("made_by", "gpdp")),
                    description=desc, author="gpdp", author_email="gpdp@localhost",
                    code_permalink="https://pypi.org/project/gpdp", **kwargs)
            except BaseException as exc:  # an error or Ctrl-C half-way: no half-written dataset stays behind
                shutil.rmtree(path, ignore_errors=True)
                if isinstance(exc, Exception):
                    raise DatasetError(f"cannot write Minari dataset {dataset_id}: {exc}") from None
                raise

    @classmethod
    def from_minari(cls, dataset_or_id, root: str | os.PathLike | None = None) -> OfflineDataset:
        """Read a locally present Minari dataset (an id or a `MinariDataset`)."""
        minari = _import_minari()
        with _minari_root(root):
            if isinstance(dataset_or_id, str):
                try:
                    ds = minari.load_dataset(dataset_or_id, download=False)
                except Exception as exc:  # minari raises FileNotFoundError, ValueError, KeyError...
                    said = str(exc).replace(" Use download=True to download the dataset.", "")
                    hint = (" (gpdp reads local Minari datasets; `minari download ID` fetches a published one)"
                            if isinstance(exc, FileNotFoundError) else "")
                    raise DatasetError(f"cannot load Minari dataset {dataset_or_id!r}: {said}{hint}") from None
            else:
                ds = dataset_or_id
            parts: dict[str, list] = {k: [] for k in FIELDS}
            sources: list[np.ndarray] = []
            for ep in ds.iterate_episodes():
                obs = np.asarray(ep.observations)
                if obs.dtype == object or obs.ndim != 2:
                    raise DatasetError("only flat Box observations are supported for Minari import")
                parts["observations"].append(obs[:-1])
                parts["next_observations"].append(obs[1:])
                parts["actions"].append(np.asarray(ep.actions))
                parts["rewards"].append(np.asarray(ep.rewards))
                parts["terminations"].append(np.asarray(ep.terminations, dtype=bool))
                parts["truncations"].append(np.asarray(ep.truncations, dtype=bool))
                if isinstance(ep.infos, dict) and "source" in ep.infos:
                    sources.append(np.asarray(ep.infos["source"]))
            if not parts["rewards"]:
                raise DatasetError("Minari dataset has no episodes")
            arrays = {k: np.concatenate(v) for k, v in parts.items()}
            if sources and len(sources) == len(parts["rewards"]):
                arrays["sources"] = np.concatenate(sources)
            meta: dict[str, Any] = {}
            try:
                meta = json.loads(ds.spec.description or "{}")
                if not isinstance(meta, dict):
                    meta = {}
            except (json.JSONDecodeError, AttributeError):
                meta = {}
            meta.pop("schema_version", None)
            space = ds.spec.action_space
            if hasattr(space, "low"):
                meta["action_low"] = np.asarray(space.low, dtype=np.float64).tolist()
                meta["action_high"] = np.asarray(space.high, dtype=np.float64).tolist()
            if ds.spec.env_spec is not None:
                meta.setdefault("env_id", ds.spec.env_spec.id)
            meta["imported_from_minari"] = ds.spec.dataset_id
            return cls.from_arrays(arrays, meta)

    # --- summary ------------------------------------------------------------------------------------

    def summary(self) -> dict[str, Any]:
        rets = self.episode_returns()
        lengths = self.episode_lengths()
        out: dict[str, Any] = {
            "env_id": self.metadata.get("env_id"),
            "transitions": len(self),
            "episodes": self.num_episodes,
            "obs_dim": int(self.observations.shape[1]),
            "action_dim": int(self.actions.shape[1]),
            "terminated_episodes": int(self.terminations[self.episode_ends - 1].sum()),
            "returns": _stats(rets),
            "lengths": _stats(lengths),
            "best_episode": {"index": int(np.argmax(rets)), "return": float(rets.max()),
                             "length": int(lengths[int(np.argmax(rets))])},
            "hash": self.content_hash(),
        }
        if "reset_seeds" in self.metadata or str(self.metadata.get("made_by", "")).startswith("gpdp collect dataset"):
            # datasets collected before the option existed used the protocol rule
            out["reset_seeds"] = self.metadata.get("reset_seeds", "protocol")
        ep_src = self.episode_sources()
        if ep_src is not None:
            names = self.metadata.get("source_names") or {}
            per = {}
            for s in np.unique(ep_src):
                sel = ep_src == s
                label = names[int(s)] if isinstance(names, list) and int(s) < len(names) else str(int(s))
                per[label] = {"transitions": int((self.sources == s).sum()), "episodes": int(sel.sum()),
                              "returns": _stats(rets[sel]), "lengths": _stats(lengths[sel])}
            out["per_source"] = per
            switches = self.metadata.get("medium_switch_steps")
            if isinstance(names, list) and "medium" in names and switches:
                med = lengths[ep_src == names.index("medium")]
                if len(med) == len(switches):  # the medium-expert recipe (gpdp.collect)
                    sw = np.asarray(switches)
                    # an episode of length L took a random action iff L > its switch step
                    out["medium_switch"] = {"episodes": int(len(sw)), "first": int(sw.min()), "last": int(sw.max()),
                                            "ended_before_switch": int(np.sum(med <= sw))}
        return out


def _stats(x: np.ndarray) -> dict[str, float]:
    x = np.asarray(x, dtype=np.float64)
    return {"min": float(x.min()), "median": float(np.median(x)), "mean": float(x.mean()),
            "max": float(x.max()), "std": float(x.std())}


def _import_minari():
    try:
        import minari
    except ImportError:
        raise DatasetError("Minari support needs the optional extra: pip install 'gpdp[minari]'") from None
    return minari


class _minari_root:
    """Temporarily point MINARI_DATASETS_PATH at `root` (None: leave it alone)."""

    def __init__(self, root):
        self.root = None if root is None else str(Path(root).resolve())

    def __enter__(self):
        self.old = os.environ.get("MINARI_DATASETS_PATH")
        if self.root is not None:
            Path(self.root).mkdir(parents=True, exist_ok=True)
            os.environ["MINARI_DATASETS_PATH"] = self.root

    def __exit__(self, *exc):
        if self.root is not None:
            if self.old is None:
                os.environ.pop("MINARI_DATASETS_PATH", None)
            else:
                os.environ["MINARI_DATASETS_PATH"] = self.old
        return False


def format_summary(s: dict[str, Any]) -> str:
    def fmt(st):
        return f"min {st['min']:.1f}  median {st['median']:.1f}  max {st['max']:.1f}  (mean {st['mean']:.1f})"

    lines = [
        f"env: {s['env_id']}",
        f"transitions: {s['transitions']}",
        f"episodes: {s['episodes']} ({s['terminated_episodes']} terminated)",
        f"dims: obs {s['obs_dim']}, action {s['action_dim']}",
        f"returns: {fmt(s['returns'])}",
        f"lengths: {fmt(s['lengths'])}",
        f"best episode: #{s['best_episode']['index']} return {s['best_episode']['return']:.1f} "
        f"length {s['best_episode']['length']}",
    ]
    for name, p in (s.get("per_source") or {}).items():
        lines.append(f"source {name}: {p['transitions']} transitions, {p['episodes']} episodes, "
                     f"returns {fmt(p['returns'])}")
    if "medium_switch" in s:
        m = s["medium_switch"]
        lines.append(f"medium switch steps: {m['first']}..{m['last']}; {m['ended_before_switch']} of {m['episodes']} "
                     "medium episodes ended before their switch (no random action)")
    if "reset_seeds" in s:
        rule = s["reset_seeds"]
        lines.append(f"reset seeds: {rule} (" + ("every episode reset with seed + 2203: one start state)"
                                               if rule == "authors" else "every episode from its own reset seed)"))
    lines.append(f"hash: {s['hash']}")
    return "\n".join(lines)
