"""Atomic outputs, run provenance, and parameter checkpoints (params + resolved config + versions).

Every file the library writes goes through `atomic_write_bytes`: written to a temporary file in the
same directory, flushed and fsynced, then renamed over the target, so an interruption or a full disk
never leaves a half-written output and never destroys the previous one.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import functools
import hashlib
import json
import os
import platform
import subprocess
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from gpdp.errors import CheckpointError, GPDPError, OutputExistsError

CHECKPOINT_FORMAT = 1


def check_output(path: str | os.PathLike, force: bool) -> Path:
    """Refuse to overwrite an existing output unless `force`; check that its folder is writable."""
    path = Path(path)
    if path.exists() and not force:
        raise OutputExistsError(f"{path} already exists; pass --force to overwrite it")
    parent = path.parent if str(path.parent) else Path(".")
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise GPDPError(f"cannot create output folder {parent}: {exc.strerror}") from None
    if not os.access(parent, os.W_OK):
        raise GPDPError(f"output folder {parent} is not writable")
    return path


def output_folder(path: str | os.PathLike, create: bool = True) -> Path:
    """The folder a command writes into: a file of that name is an error, not an OSError from deep inside (as is a
    folder that cannot be made); `create=False` only checks, for a command that makes it after more checks."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise GPDPError(f"{path} is a file, not a folder: name a folder for the output")
    if create:
        try:
            path.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise GPDPError(f"cannot create output folder {path}: {exc.strerror}") from None
    return path


@contextlib.contextmanager
def training_lock(out: str | os.PathLike):
    """Hold an exclusive lock on the run folder `out` while training into it: a second trainer of the same
    folder (a second `--resume`, two sweeps over one campaign) stops with a GPDPError instead of interleaving
    its checkpoints with the first's. The lock is on the folder itself (flock), so it leaves no file behind and
    the operating system releases it when the process ends, however it ends. No lock where there is no flock
    (not POSIX, or a filesystem that refuses it)."""
    try:
        import fcntl
    except ImportError:
        yield
        return
    fd = os.open(out, os.O_RDONLY)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise GPDPError(f"{out} is being trained by another process right now; wait for it to finish, or stop "
                            "it (SIGTERM keeps its checkpoint) and resume") from None
        except OSError:  # a filesystem without flock (some network mounts): train unlocked, as before
            pass
        yield
    finally:
        os.close(fd)


def atomic_write(path: str | os.PathLike, write: Callable[[Any], None], mode: str = "wb") -> Path:
    """Call `write(fileobj)` on a temporary file beside `path`, then rename it onto `path`."""
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    try:
        parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=parent)
    except OSError as exc:
        raise GPDPError(f"cannot write {path}: {exc.strerror or exc}") from None
    try:
        with os.fdopen(fd, mode) as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except OSError as exc:
        _unlink_quietly(tmp)
        raise GPDPError(f"cannot write {path}: {exc.strerror or exc}; the previous file is untouched") from None
    except BaseException:
        _unlink_quietly(tmp)
        raise
    return path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _unlink_quietly(p: str) -> None:
    try:
        os.unlink(p)
    except OSError:
        pass


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    return atomic_write(path, lambda f: f.write(data))


def atomic_write_json(path: str | os.PathLike, obj: Any) -> Path:
    text = json.dumps(obj, indent=2, sort_keys=False, default=_json_default) + "\n"
    return atomic_write_bytes(path, text.encode())


def _json_default(o: Any):
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    if isinstance(o, tuple):
        return list(o)
    raise TypeError(f"not JSON serialisable: {type(o)}")


def read_json(path: str | os.PathLike, what: str = "file") -> dict:
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise CheckpointError(f"{what} not found: {path}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"cannot read {what} {path}: {exc}") from None
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"{what} {path} is not valid JSON (truncated or corrupt?): {exc}") from None


def git_commit() -> str | None:
    """The commit of the source tree this package runs from, with '+dirty' if its tracked files have local
    changes outside results/ (the code, docs and shipped assets that make a number; results/ holds what runs
    write, and a campaign training there must not mark every other record made beside it)."""
    here = Path(__file__).resolve().parent
    try:
        sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True,
                             timeout=5)
        if sha.returncode != 0:
            return None
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", ":(top)",
                                ":(top,exclude)results"], cwd=here, capture_output=True, text=True, timeout=5)
        return sha.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return None


def versions() -> dict[str, str]:
    import importlib.metadata as md

    out = {"python": platform.python_version(), "platform": platform.platform()}
    for pkg in ("gpdp", "jax", "jaxlib", "flax", "optax", "numpy", "gymnasium", "mujoco"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            pass
    return out


def all_packages() -> dict[str, str]:
    """name -> version of every distribution installed in this environment (what `pip freeze` would pin)."""
    import importlib.metadata as md

    return dict(sorted((d.metadata["Name"].lower(), d.version) for d in md.distributions() if d.metadata["Name"]))


def _cpuinfo() -> dict[str, str]:
    try:
        with open("/proc/cpuinfo") as f:
            first = f.read().split("\n\n")[0]
    except OSError:
        return {}
    return {k.strip(): v.strip() for k, _, v in (line.partition(":") for line in first.splitlines())}


def cpu_model() -> str:
    """The CPU's model name (Linux /proc/cpuinfo), else what the platform says."""
    return _cpuinfo().get("model name") or platform.processor() or platform.machine()


def instruction_set_path() -> str:
    """Which matmul route this machine's training takes: GPU, AMX bf16 (gpdp.kernels), or the widest CPU vector
    extension XLA's float32 products use here (AVX-512, AVX2 + FMA). Read from the CPU flags, without building
    the AMX kernel; the records' `bf16_matmul` says whether it loaded."""
    import jax

    if jax.default_backend() != "cpu":
        return f"GPU ({jax.devices()[0].device_kind})"
    from gpdp.kernels import cpu_has_amx

    flags = set(_cpuinfo().get("flags", "").split())
    if cpu_has_amx():  # the kernels' own test, so the record and the route agree
        return "AMX-BF16 (bfloat16 matmuls in gpdp.kernels; float32 with AVX-512)"
    if "avx512f" in flags:
        return "AVX-512, float32"
    if {"avx2", "fma"} <= flags:
        return "AVX2 + FMA, float32 (no AVX-512, no AMX)"
    return f"{platform.machine()}, float32"


def cpu_id() -> str:
    """The CPU's vendor, family, model and stepping (Linux /proc/cpuinfo), "" where they are not given.

    Virtual machines often show a model name as bare as "AMD EPYC" for several generations of chip; these
    numbers tell them apart (family 25 model 1 is an AVX2 Milan, family 25 model 17 an AVX-512 Genoa)."""
    info = _cpuinfo()
    parts = [info.get("vendor_id", "")] + [f"{k} {info[k]}" for k in ("cpu family", "model", "stepping")
                                           if info.get(k)]
    return " ".join(p for p in parts if p).replace("cpu family", "family")


@functools.cache  # the kernel set is chosen when the libraries load and cannot change in a process
def blas_kernels() -> str:
    """The BLAS libraries numpy and scipy run here and the kernel set each picked, e.g. "openblas 0.3.31 SkylakeX".

    OpenBLAS chooses its kernels by CPU type, and OPENBLAS_CORETYPE overrides the choice. The GP guidance is
    rebuilt from guidance.npz with numpy and LAPACK whenever a policy loads, so two kernel sets give it other last
    bits and a guided evaluation other episodes: on an AMD EPYC family 26 model 2, OpenBLAS's Haswell kernels
    (forced there by OPENBLAS_CORETYPE) and its SkylakeX ones (its own choice) evaluated one GPDP snapshot
    differently, and the SkylakeX ones as a family 25 model 17 did (results/walker2d-v5-paper-scale/README.md)."""
    try:
        import numpy  # noqa: F401  (maps the BLAS libraries that threadpoolctl reads)
        import scipy.linalg  # noqa: F401
        from threadpoolctl import threadpool_info

        infos = [i for i in threadpool_info() if i.get("user_api") == "blas"]
    except Exception:  # noqa: BLE001  (a record names what it can; the machine's BLAS is not worth a failure)
        return ""
    return "; ".join(sorted({" ".join(str(i[k]) for k in ("internal_api", "version", "architecture") if i.get(k))
                             for i in infos}))


def machine() -> dict[str, Any]:
    """The machine a number was made on: what `gpdp bench` and every record name."""
    return {"cpus": os.cpu_count(), "processor": platform.machine(), "cpu_model": cpu_model(),
            "cpu_id": cpu_id(), "instruction_set": instruction_set_path(), "blas": blas_kernels()}


def last_machine(out: Path | str) -> dict[str, Any] | None:
    """The machine that last started or resumed the run in `out` (its history.json), None without one."""
    try:
        history = json.loads((Path(out) / "history.json").read_text())
        calls = [history.get("started") or {}, *(history.get("resumed") or [])]
        return next((c["machine"] for c in reversed(calls) if c.get("machine")), None)
    except (OSError, ValueError, AttributeError, TypeError):
        return None


def machine_phrase(m: dict[str, Any]) -> str:
    """A record's machine in one phrase that tells CPU types apart: model name, CPU id where the record has
    one (older records do not), matmul route; e.g. "AMD EPYC AuthenticAMD family 25 model 17, AVX-512, float32"."""
    cpu_id_part = f" {m['cpu_id']}" if m.get("cpu_id") else ""
    return f"{m.get('cpu_model', '?')}{cpu_id_part}, {m.get('instruction_set')}"


def other_cpu_hint(out: Path | str, diff: dict[str, Any]) -> str:
    """What to add to a refused resume whose dataset differs and whose run last ran on another CPU type: a
    dataset rolled out again there is another dataset (results/walker2d-v5-paper-scale/README.md), so the run can
    only continue where it started."""
    then = last_machine(out)
    if "dataset_hash" not in diff or then is None or same_cpu_type(then, now := machine()):
        return ""
    return (f". The run last ran on another CPU type ({machine_phrase(then)}; this machine: "
            f"{machine_phrase(now)}), and a dataset "
            "made again by `gpdp collect dataset` on another CPU type can differ in its last bits and then in "
            "its trajectories: continue the run on the CPU type that made its dataset, or start a new one")


def same_cpu_type(a: dict[str, Any], b: dict[str, Any]) -> bool:
    """Whether two records' machines share a matmul route and, where both name it, a CPU id."""
    if a.get("instruction_set") != b.get("instruction_set"):
        return False
    return not (a.get("cpu_id") and b.get("cpu_id")) or a["cpu_id"] == b["cpu_id"]


def provenance() -> dict[str, Any]:
    return {
        "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "git_commit": git_commit(),
        "versions": versions(),
        "machine": machine(),
        "bf16_matmul": _bf16_matmul_status(),
        "packages": all_packages(),
    }


def _bf16_matmul_status() -> str:
    from gpdp.kernels import status

    return status()


def record_run_start(out: Path | str, resumed: bool, settings: dict[str, Any] | None = None,
                     step: int | None = None) -> dict[str, Any]:
    """Append this call's provenance to `out/history.json` ({"started": ..., "resumed": [...]}) and return it.

    `settings` (the run's named choices, a profile's name among them) are kept with the call that made them.
    A resume keeps the step it resumed from (`from_step`), so the history says which machine and code trained which
    stretch of a run that continued over several machines.

    A long run is saved hours (and often several commits) after it started, so the agent's own
    `provenance` (taken at save time) does not say which code trained it; this history does.
    """
    path = Path(out) / "history.json"
    history: dict[str, Any] = {}
    if resumed and path.exists():
        history = read_json(path, "run history")
    entry = provenance()
    if settings:
        entry["settings"] = settings
    if resumed and step is not None:
        entry["from_step"] = int(step)
    if "started" not in history:
        history = {"started": entry, "resumed": []}
    else:
        history.setdefault("resumed", []).append(entry)
    atomic_write_json(path, history)
    return history


def drop_log_rows_after(path: Path | str, step: int) -> int:
    """Drop the rows of a run's `progress.csv` logged after its last checkpoint (at update or env step `step`).

    A process killed without SIGTERM (power loss, kill -9) may have logged rows after the checkpoint it resumes
    from; the resume logs those steps again, so without this the log would hold them twice. The header is kept
    as it is (a run started before a column existed keeps its header). Returns the number of rows dropped.
    """
    import csv
    import io

    path = Path(path)
    if not path.exists() or path.stat().st_size == 0:
        return 0
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    header, body = rows[0], [r for r in rows[1:] if r]
    kept = [r for r in body if r[0].isdigit() and int(r[0]) <= step]
    if len(kept) != len(body):
        text = io.StringIO()
        csv.writer(text).writerows([header, *kept])
        atomic_write_bytes(path, text.getvalue().encode())
    return len(body) - len(kept)


# ---------------------------------------------------------------------------------------------------
# Parameter checkpoints: a msgpack file of a pytree of arrays plus a JSON header.


def tree_to_bytes(tree: Any) -> bytes:
    from flax import serialization

    return serialization.msgpack_serialize(_to_numpy(tree))


def tree_from_bytes(data: bytes, path: Path | str = "checkpoint") -> Any:
    from flax import serialization

    try:
        return serialization.msgpack_restore(data)
    except Exception as exc:  # msgpack raises several unrelated types for truncated input
        raise CheckpointError(f"cannot decode {path}: truncated or corrupt ({type(exc).__name__})") from None


def _to_numpy(tree: Any) -> Any:
    import jax

    return jax.tree_util.tree_map(lambda x: np.asarray(x), tree)


def params_hash(tree: Any) -> str:
    """SHA-256 over every leaf (path, dtype, shape, bytes) of a pytree, in sorted path order."""
    import jax

    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    items = sorted((jax.tree_util.keystr(p), np.asarray(v)) for p, v in leaves)
    h = hashlib.sha256()
    for key, arr in items:
        arr = np.ascontiguousarray(arr)
        h.update(key.encode())
        h.update(str(arr.dtype).encode())
        h.update(str(arr.shape).encode())
        h.update(arr.tobytes())
    return h.hexdigest()


def save_params(directory: str | os.PathLike, name: str, params: Any, header: dict) -> Path:
    """Write `<name>.msgpack` (params) and `<name>.json` (header + format + hash + provenance)."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    blob = tree_to_bytes(params)
    meta = dict(header)
    meta["format"] = CHECKPOINT_FORMAT
    meta["params_hash"] = params_hash(params)
    meta.setdefault("provenance", provenance())
    atomic_write_bytes(directory / f"{name}.msgpack", blob)
    atomic_write_json(directory / f"{name}.json", meta)
    return directory / f"{name}.msgpack"


def load_params(directory: str | os.PathLike, name: str, kind: str | None = None) -> tuple[Any, dict]:
    directory = Path(directory)
    if not directory.exists():
        raise CheckpointError(f"checkpoint not found: {directory}")
    meta = read_json(directory / f"{name}.json", what="checkpoint header")
    fmt = meta.get("format")
    if not isinstance(fmt, int) or fmt > CHECKPOINT_FORMAT:
        raise CheckpointError(
            f"checkpoint {directory} has format {fmt!r}; this gpdp reads format <= {CHECKPOINT_FORMAT} "
            "(upgrade gpdp)")
    if kind is not None and meta.get("kind") != kind:
        raise CheckpointError(f"checkpoint {directory} holds a {meta.get('kind')!r} agent, not {kind!r}")
    blob_path = directory / f"{name}.msgpack"
    try:
        blob = blob_path.read_bytes()
    except FileNotFoundError:
        raise CheckpointError(f"checkpoint file not found: {blob_path}") from None
    params = tree_from_bytes(blob, blob_path)
    if meta.get("params_hash") and params_hash(params) != meta["params_hash"]:
        raise CheckpointError(f"checkpoint {blob_path} does not match the hash in its header (corrupt?)")
    return params, meta


def describe_checkpoint(directory: str | os.PathLike) -> str:
    """A summary of a checkpoint folder: kind, environment, steps, and `params-hash:` of its parameters.

    The hash is recomputed from the parameter file (not copied from the header), so two runs can be
    compared by this line alone.
    """
    directory = Path(directory)
    if directory.is_file() and directory.suffix == ".npz":
        raise CheckpointError(f"{directory} is a file, not a checkpoint folder; a dataset is described by "
                              f"gpdp dataset info {directory}")
    if not directory.is_dir():
        raise CheckpointError(f"checkpoint folder not found: {directory}")
    headers = sorted(p for p in directory.glob("*.json")
                     if p.with_suffix(".msgpack").exists())
    if not headers:
        if (directory / "loop.json").exists() and (directory / "state.msgpack").exists():
            return _describe_unfinished_run(directory)
        raise CheckpointError(f"{directory} holds no checkpoint (no NAME.json beside a NAME.msgpack)")
    lines = [f"checkpoint: {directory}"]
    for header in headers:
        name = header.stem
        meta = read_json(header, "checkpoint header")
        if "format" not in meta:
            continue
        params, meta = load_params(directory, name)
        lines.append(f"[{name}] kind: {meta.get('kind')}  env: {meta.get('env_id')}  "
                     f"trained steps: {meta.get('trained_steps')}  format: {meta.get('format')}")
        prov = meta.get("provenance") or {}
        if prov:
            lines.append(f"[{name}] created: {prov.get('created')}  commit: {prov.get('git_commit')}")
        n = sum(int(np.asarray(x).size) for x in _leaves(params))
        lines.append(f"[{name}] parameters: {n}")
        for key in ("profile", "guidance_profile", "dataset_hash"):
            if meta.get(key):
                lines.append(f"[{name}] {key.replace('_', ' ')}: {meta[key]}")
        cfg = _effective_config(meta)
        sampling = [f"{k}={cfg[k]}" for k in ("sampler_variance", "guidance_mode", "guide_last_step",
                                              "clip_guided_mean", "guidance_variance") if k in cfg]
        if sampling:
            lines.append(f"[{name}] sampling: {' '.join(sampling)}")
        g = meta.get("guidance")
        if g:
            source = g.get("signal_variance_source", "fit")
            sp2 = g.get("signal_variance")
            kind = (f"sparse GP with {g['inducing']} inducing points" if g.get("inducing") else "exact GP")
            lines.append(f"[{name}] guidance: {kind} on {g.get('points')} states of the {g.get('episodes', 1)} best "
                         f"episode(s), targets {g.get('targets')}, signal variance "
                         f"{sp2:.4g} ({'fitted' if source == 'fit' else 'fixed at ' + source}), lengthscale "
                         f"{g.get('lengthscale')}, noise variance {g.get('noise_variance'):.3g}, standardised inputs "
                         f"{g.get('standardized_inputs', True)}, eq. 11 candidates with "
                         f"{g.get('candidate_variance', 'beta')} noise")
        lines.append(f"params-hash: {params_hash(params)}" if name in ("policy", "agent")
                     else f"params-hash[{name}]: {params_hash(params)}")
    shipped = directory / "shipped.json"
    if shipped.exists():
        lines += _describe_shipped(read_json(shipped, "shipped-agent record"))
    return "\n".join(lines)



def _describe_unfinished_run(directory: Path) -> str:
    """A training run stopped before its end (its resumable state, no agent yet): how far it got, whether its
    state file is the one its loop.json names (what a resume checks first), where it last ran, its snapshots."""
    config = read_json(directory / "config.json", "run config") if (directory / "config.json").exists() else {}
    for _ in range(2):  # a run still training may write its next checkpoint between the two reads: read again
        loop = read_json(directory / "loop.json", "loop state")
        state_hash = params_hash(tree_from_bytes((directory / "state.msgpack").read_bytes(),
                                                 directory / "state.msgpack"))
        if state_hash == loop.get("state_hash"):
            break
    total = config.get("steps", config.get("total_steps"))
    snapshots = sorted(p.name for p in (directory / "snapshots").glob("step-*")) if (directory / "snapshots").is_dir() \
        else []
    last = directory / "snapshots" / snapshots[-1] / "agent.json" if snapshots else None
    if last is not None and last.exists():
        kind = read_json(last, "snapshot header").get("kind")
    else:  # no snapshot yet: a field only that agent's config has
        kind = next((k for field, k in (("eta", "dql"), ("expectile", "gpdp"), ("polyak", "sac")) if field in config),
                    "unknown")
    lines = [f"unfinished run: {directory}",
             f"kind: {kind}  step: {int(loop['step']):,} of {f'{int(total):,}' if total else '?'}  "
             f"seed: {config.get('seed', '?')}"]
    if state_hash == loop.get("state_hash"):
        lines.append(f"state: state.msgpack is the state loop.json names (hash {state_hash[:12]}); a resume continues "
                     f"from step {int(loop['step']):,}")
    else:
        lines.append(f"state: state.msgpack does NOT match loop.json (hash {state_hash[:12]}, loop.json names "
                     f"{str(loop.get('state_hash'))[:12]}): a resume refuses it")
    then = last_machine(directory)
    if then is not None:
        lines.append(f"last ran on: {machine_phrase(then)}")
    if snapshots:
        lines.append(f"snapshots: {len(snapshots)} ({snapshots[0]} ... {snapshots[-1]})")
    lines.append(f"resume: the command that started it, with --resume (gpdp train {kind} ... --out {directory} "
                 "--resume), or the sweep that runs it again")
    return "\n".join(lines)

def _describe_shipped(rec: dict) -> list[str]:
    """The provenance lines of an agent shipped with the package (its `shipped.json`)."""
    lines = [f"shipped as: {rec.get('name')}  from run: {rec.get('source_run')} ({rec.get('why_this_run')})",
             f"trained by: {rec.get('trained_by')}; {rec.get('updates')} updates, training seed "
             f"{rec.get('training_seed')}"]
    if rec.get("guidance_by"):
        lines.append(f"guidance by: {rec['guidance_by']}")
    lines.append(f"dataset: hash {rec.get('dataset_hash')}, {rec.get('dataset_recipe')}")
    ev = rec.get("evaluation") or {}
    if ev:
        where = rec.get("evaluation_record") or {}
        where = f"{where.get('results')}, {where.get('algorithm')} seed {where.get('training_seed')}"
        lines.append(f"committed evaluation ({where}, {rec.get('evaluation_episode_seeds')} "
                     f"episode seeds): normal {ev['normal']['average']:.1f} avg / {ev['normal']['maximum']:.1f} max, "
                     f"shifted {ev['shifted']['average']:.1f} / {ev['shifted']['maximum']:.1f}")
    seeds = rec.get("all_training_seeds")
    if seeds:
        avgs = seeds["averages"]
        lines.append(f"all training seeds of that run ({seeds['preset']}, seeds {seeds['seeds']}): normal averages "
                     f"{avgs['normal']}, shifted {avgs['shifted']}")
    lines.append(f"shipped from commit: {rec.get('shipped_from_commit')}")
    return lines


# kind -> a function from a saved config dict to the config dict the agent loads with (missing fields at their
# defaults). Agents register themselves where they live (gpdp.agents), so this layer imports none of them.
_CONFIG_LOADERS: dict[str, Callable[[dict], dict]] = {}


def register_config_loader(kind: str, loader: Callable[[dict], dict]) -> None:
    """Let `describe_checkpoint` show a `kind` checkpoint's config as the agent resolves it."""
    _CONFIG_LOADERS[kind] = loader


def _effective_config(meta: dict) -> dict:
    """A checkpoint's config with the fields its gpdp did not yet have at their defaults (as it loads); the raw
    saved config for a kind that registered no loader."""
    cfg = meta.get("config") or {}
    loader = _CONFIG_LOADERS.get(meta.get("kind"))
    if loader is None:
        return cfg
    try:
        return loader(cfg)
    except (CheckpointError, TypeError):
        return cfg


def _leaves(tree: Any) -> list:
    import jax

    return jax.tree_util.tree_leaves(tree)
