"""The offline training loop shared by GPDP and Diffusion-QL.

- the dataset lives on the device; batches are sampled inside the jitted update from
  `fold_in(root_key, step)`, so a run is a pure function of (dataset, config, seed) and a resumed run
  draws exactly the batches an uninterrupted one would;
- `updates_per_dispatch` updates run per call through `lax.scan`, two updates per loop iteration
  (`SCAN_UNROLL`);
- every `checkpoint_every` updates the whole train state goes to `state.msgpack` + `loop.json` atomically;
  `--resume` continues from there. Ctrl-C or SIGTERM lets the dispatch in progress finish, checkpoints it and
  raises `gpdp.Interrupted` (gpdp.interrupt); a second Ctrl-C aborts at once;
- a non-finite loss stops training with a message naming the loss and the step, and the last good
  checkpoint is kept.
"""

from __future__ import annotations

import csv
import json
import os
import time
from collections.abc import Callable
from dataclasses import asdict, fields
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from gpdp.checkpoint import (
    atomic_write_bytes,
    atomic_write_json,
    drop_log_rows_after,
    other_cpu_hint,
    output_folder,
    params_hash,
    read_json,
    record_run_start,
    training_lock,
    tree_from_bytes,
    tree_to_bytes,
)
from gpdp.data import OfflineDataset
from gpdp.errors import CheckpointError, DatasetError, GPDPError
from gpdp.interrupt import GracefulStop, Interrupted


def resident_memory_mb() -> float | None:
    """Current resident set size of this process (Linux /proc), in MiB; None where unavailable."""
    try:
        with open("/proc/self/statm") as f:
            pages = int(f.read().split()[1])
        return pages * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        return None


class DeviceData(NamedTuple):
    observations: jax.Array  # (n, obs_dim)
    actions: jax.Array  # (n, action_dim), normalised to [-1, 1]
    rewards: jax.Array  # (n,)
    next_observations: jax.Array  # (n, obs_dim)
    terminations: jax.Array  # (n,) float 0/1


class Batch(NamedTuple):
    observations: jax.Array
    actions: jax.Array
    rewards: jax.Array
    next_observations: jax.Array
    terminations: jax.Array


def normalise_actions(actions: np.ndarray, low, high) -> np.ndarray:
    low = np.asarray(low, np.float32)
    high = np.asarray(high, np.float32)
    return np.clip(2.0 * (actions - low) / (high - low) - 1.0, -1.0, 1.0).astype(np.float32)


def action_bounds(ds: OfflineDataset) -> tuple[np.ndarray, np.ndarray]:
    """The action box the agents normalise to [-1, 1]: the dataset's metadata bounds (validated against its
    actions on load), or [-1, 1] when it names none and its actions lie inside; otherwise a DatasetError, since
    clipping such actions to [-1, 1] would train a policy on actions the dataset does not hold."""
    d = ds.actions.shape[1]
    if "action_low" in ds.metadata and "action_high" in ds.metadata:
        return (np.broadcast_to(np.asarray(ds.metadata["action_low"], np.float32), (d,)),
                np.broadcast_to(np.asarray(ds.metadata["action_high"], np.float32), (d,)))
    lo, hi = float(ds.actions.min()), float(ds.actions.max())
    if lo < -1.0 - 1e-6 or hi > 1.0 + 1e-6:
        raise DatasetError(f"the dataset's metadata names no action bounds (action_low/action_high) and its actions "
                           f"span [{lo:.4g}, {hi:.4g}], outside the default [-1, 1]; add the environment's bounds "
                           "to the metadata (gpdp collect and Minari datasets carry them)")
    return -np.ones(d, np.float32), np.ones(d, np.float32)


def device_data(ds: OfflineDataset) -> DeviceData:
    low, high = action_bounds(ds)
    return DeviceData(jnp.asarray(ds.observations, jnp.float32),
                      jnp.asarray(normalise_actions(ds.actions, low, high)),
                      jnp.asarray(ds.rewards, jnp.float32), jnp.asarray(ds.next_observations, jnp.float32),
                      jnp.asarray(ds.terminations, jnp.float32))


def sample_batch(data: DeviceData, key, batch_size: int) -> Batch:
    idx = jax.random.randint(key, (batch_size,), 0, data.rewards.shape[0])
    return Batch(*(x[idx] for x in data))


# Two updates per scan iteration let XLA start the next update's independent work (its batch, the diffusion
# loss) while the current one's critic chain still holds a core: measured on the 2-core CPU, interleaved in
# one process, 145.4 vs 139.5 GPDP updates/s (unroll 4: 141.9) and 52.5 vs 51.2 for Diffusion-QL. The
# arithmetic of an update is unchanged but XLA fuses it differently, so parameters differ from unroll 1 by
# float rounding (max 9e-8 after 200 updates); for a fixed unroll the run stays a pure function of its inputs,
# and chunks always start at multiples of `updates_per_dispatch`, so resuming stays bit-identical.
SCAN_UNROLL = 2


def make_chunk_fn(update: Callable, batch_size: int, num_updates: int):
    """jit(state, data, root_key, start_step) -> (state, stacked metrics (num_updates, ...))."""
    return jax.jit(chunk_fn(update, batch_size, num_updates), donate_argnums=(0,))


def chunk_fn(update: Callable, batch_size: int, num_updates: int):
    """The unjitted chunk of `make_chunk_fn` (benchmarks vmap it over seeds)."""

    def chunk(state, data, root_key, start):
        def body(st, step):
            key = jax.random.fold_in(root_key, step)
            k_batch, k_update = jax.random.split(key)
            st, metrics = update(st, sample_batch(data, k_batch, batch_size), k_update)
            return st, metrics

        return jax.lax.scan(body, state, start + jnp.arange(num_updates, dtype=jnp.uint32),
                            unroll=min(SCAN_UNROLL, num_updates))

    return chunk


def _dispatch_hint(diff: dict) -> str:
    """What to add to a refused resume whose updates per dispatch differ: a run shorter than the default
    dispatches all its updates at once (the agents take min(updates_per_dispatch, steps)), so another --steps
    changes it, and the dispatch size is part of the run (it changes the parameters)."""
    if "updates_per_dispatch" not in diff:
        return ""
    saved = diff["updates_per_dispatch"][0]
    return (f". A run of fewer updates than the default per dispatch runs them all in one, so a new --steps changes "
            f"its updates per dispatch; pass --updates-per-dispatch {saved} to resume this one")


def run_training(*, name: str, config, out: Path, dataset: OfflineDataset, init_state, update: Callable,
                 total_steps: int, batch_size: int, updates_per_dispatch: int, checkpoint_every: int,
                 log_every: int, seed: int, resume: bool, force: bool, progress: bool | None,
                 stop_after: int | None = None, extra_config: dict | None = None,
                 snapshot_every: int | None = None,
                 on_snapshot: Callable[[Any, int], None] | None = None,
                 resume_ignore: tuple[str, ...] = ()) -> dict[str, Any]:
    """Train `init_state` with `update(state, batch, key) -> (state, metrics)` for `total_steps` updates.

    `on_snapshot(state, step)` is called every `snapshot_every` updates (a multiple of `updates_per_dispatch`),
    for learning curves: the caller keeps the acting parameters of that point (`snapshots/step-N/`).
    `resume_ignore` names config fields that do not affect the updates (GPDP's guidance options, applied after
    training): a resume may change them, or meet them missing from a run started by an older gpdp.
    """
    from tqdm.auto import tqdm

    out = output_folder(out, create=False)
    if checkpoint_every % updates_per_dispatch or log_every % updates_per_dispatch or (
            snapshot_every and snapshot_every % updates_per_dispatch):
        raise GPDPError("checkpoint_every, log_every and snapshot_every must be multiples of updates_per_dispatch")
    config_dict = {**asdict(config), **(extra_config or {})}
    config_dict = json.loads(json.dumps(config_dict))
    loop_file = out / "loop.json"
    data = device_data(dataset)  # before anything is written: a dataset it cannot train on leaves no run folder
    if out.exists() and any(out.iterdir()) and not resume and not force:
        raise GPDPError(f"{out} already holds a run; pass --resume to continue it or --force to start over")
    output_folder(out)
    with training_lock(out):  # one trainer per run folder: a second one stops with an error

        state = init_state
        step = 0
        if resume and loop_file.exists():
            saved = read_json(out / "config.json", "run config")
            # a field the saved run lacks was added to gpdp later, with a default that keeps the old behaviour
            defaults = {f.name: f.default for f in fields(config)}
            defaults = json.loads(json.dumps(defaults, default=str))
            diff = {k: (saved.get(k), v) for k, v in config_dict.items()
                    if k not in ("total_steps", "steps", *resume_ignore) and saved.get(k, defaults.get(k)) != v}
            if diff:
                raise CheckpointError(f"cannot resume {out}: configuration differs (saved, requested): {diff}"
                                      + other_cpu_hint(out, diff) + _dispatch_hint(diff))
            meta = read_json(loop_file, "loop state")
            restored = tree_from_bytes((out / "state.msgpack").read_bytes(), out / "state.msgpack")
            try:
                state = serialization.from_state_dict(state, jax.tree_util.tree_map(jnp.asarray, restored))
            except (ValueError, KeyError) as exc:
                raise CheckpointError(f"cannot restore {out}/state.msgpack into a {name} agent: {exc}") from None
            if params_hash(serialization.to_state_dict(state)) != meta["state_hash"]:
                raise CheckpointError(f"{out}/state.msgpack does not match its loop.json (corrupt checkpoint?)")
            step = int(meta["step"])
            drop_log_rows_after(out / "progress.csv", step)  # rows a killed process logged past the checkpoint
        else:
            atomic_write_json(out / "config.json", config_dict)
            with open(out / "progress.csv", "w", newline="") as f:
                f.write("")
        history = record_run_start(out, resumed=step > 0, step=step)

        def checkpoint(state, step):
            sd = serialization.to_state_dict(jax.device_get(state))
            atomic_write_bytes(out / "state.msgpack", tree_to_bytes(sd))
            atomic_write_json(loop_file, {"step": step, "state_hash": params_hash(sd)})

        root_key = jax.random.fold_in(jax.random.PRNGKey(seed), 1)
        # every dispatch runs `updates_per_dispatch` updates, except a shorter last one when total_steps is not a
        # multiple (chunks still start at multiples, so a resumed run dispatches exactly the same chunks)
        chunks = {updates_per_dispatch: make_chunk_fn(update, batch_size, updates_per_dispatch)}
        stop = GracefulStop(f"training {name}").__enter__()
        progress_path = out / "progress.csv"
        header_needed = progress_path.stat().st_size == 0 if progress_path.exists() else True
        acc: dict[str, list] = {}
        t0 = time.perf_counter()
        t_mark, step_mark = t0, step
        done_this_call = 0
        bar = tqdm(total=total_steps, initial=step, desc=f"train {name}", unit="upd", smoothing=0.1,
                   disable=(None if progress is None else not progress))
        try:
            while step < total_steps:
                if stop.requested or (stop_after is not None and done_this_call >= stop_after):
                    break
                # the chunk donates `state`: until `state = new_state` below, only new_state holds the run (a
                # signal now only sets stop.requested, so nothing interrupts this block half-way)
                n = min(updates_per_dispatch, total_steps - step)
                if n not in chunks:
                    chunks[n] = make_chunk_fn(update, batch_size, n)
                new_state, metrics = chunks[n](state, data, root_key, jnp.uint32(step))
                metrics = jax.device_get(metrics)
                for k, v in metrics.items():
                    bad = ~np.isfinite(v)
                    if bad.any():
                        first = step + int(np.argmax(bad)) + 1
                        raise GPDPError(f"{name}: loss {k} became non-finite at update {first}; training stopped, "
                                        f"the last good checkpoint is kept in {out}")
                    acc.setdefault(k, []).append(float(np.mean(v)))
                state = new_state
                step += n
                done_this_call += n
                bar.update(n)
                if step % log_every == 0 or step >= total_steps:
                    now = time.perf_counter()
                    row = {"step": step, **{k: float(np.mean(v)) for k, v in acc.items()},
                           "updates_per_s": round((step - step_mark) / max(now - t_mark, 1e-9), 1),
                           "elapsed_s": round(now - t0, 1), "rss_mb": round(resident_memory_mb() or -1.0, 1)}
                    t_mark, step_mark = now, step
                    acc = {}
                    with open(progress_path, "a", newline="") as f:
                        w = csv.DictWriter(f, fieldnames=list(row))
                        if header_needed:
                            w.writeheader()
                            header_needed = False
                        w.writerow(row)
                    bar.set_postfix({k: f"{v:.3g}" for k, v in row.items() if k.endswith("loss")})
                if snapshot_every and on_snapshot is not None and step % snapshot_every == 0:
                    on_snapshot(state, step)  # before the checkpoint: a resumed run never skips a snapshot
                if step % checkpoint_every == 0 or step >= total_steps:
                    checkpoint(state, step)
        finally:
            bar.close()
            stop.__exit__(None, None, None)
        if stop.requested and step < total_steps:
            checkpoint(state, step)  # `state` is the result of the last finished dispatch: a clean point
            raise Interrupted(f"training {name}", step, total_steps, out, stop.first_signal)
        return {"state": state, "step": step, "done": step >= total_steps, "interrupted": False,
                "elapsed_s": time.perf_counter() - t0, "steps_this_call": done_this_call, "history": history}
