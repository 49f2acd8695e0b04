"""What the two diffusion agents (GPDP and Diffusion-QL) share: the diffusion-network configuration."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import TYPE_CHECKING, Any

from gpdp.diffusion import SAMPLER_VARIANCES, SCHEDULES
from gpdp.errors import CheckpointError, GPDPError
from gpdp.kernels import MATMUL_PRECISIONS

if TYPE_CHECKING:
    from gpdp.data import OfflineDataset


@dataclass(frozen=True)
class DiffusionAgentConfig:
    """Noise schedule, networks and optimisation common to every diffusion agent (docs/protocol.md)."""

    num_diffusion_steps: int = 5
    """N, reverse-process steps."""
    schedule: str = "vp"
    """Noise schedule: vp (paper), linear or cosine."""
    beta_min: float = 0.1
    """VP schedule beta_min (paper 0.1; the public GPDP code used 1)."""
    beta_max: float = 10.0
    """VP schedule beta_max."""
    hidden: tuple[int, ...] = (256, 256, 256)
    """Hidden widths of every network (the noise network and the critics)."""
    activation: str = "mish"
    """Activation of every network."""
    time_embed_dim: int = 16
    """Width of the diffusion-step embedding."""
    learning_rate: float = 3e-4
    """Adam learning rate for all networks."""
    batch_size: int = 256
    """Mini-batch size."""
    discount: float = 0.99
    """Discount gamma."""
    target_update_rate: float = 0.005
    """Polyak rate eta of the target critic."""
    matmul_precision: str = "auto"
    """Precision of the networks' matmuls in training and acting: float32, bfloat16 (operands rounded to
    bfloat16, float32 accumulation, float32 parameters; on AMX CPUs through gpdp.kernels), or auto: bfloat16
    where it is accelerated (AMX CPU, GPU), float32 elsewhere; float32-blas: float32 products by the BLAS numpy
    uses (OpenBLAS in its wheels) through gpdp.kernels' FFI call, on CPU only, never picked by auto (slower end
    to end where measured, docs/performance.md). A run records the precision it resolved to."""
    sampler_variance: str = "posterior"
    """Noise of each reverse step when acting: posterior (DDPM's posterior variance, what the Diffusion-QL code
    samples with; the recommended profile) or beta (Sigma_theta = beta_i, paper eq. 3); training is unaffected."""

    def __post_init__(self):
        from gpdp.config import check_field_types, check_optimisation
        from gpdp.nets import ACTIVATIONS

        check_field_types(self)
        if self.activation not in ACTIVATIONS:
            raise GPDPError(f"unknown activation {self.activation!r}; choose one of {', '.join(ACTIVATIONS)}")
        check_optimisation(self, "target_update_rate")
        if not (0.0 < self.beta_min <= self.beta_max and math.isfinite(self.beta_max)):
            raise GPDPError(f"the VP schedule needs 0 < beta_min <= beta_max, got {self.beta_min}, {self.beta_max}")
        if self.time_embed_dim < 1:
            raise GPDPError("time_embed_dim must be >= 1")
        if self.sampler_variance not in SAMPLER_VARIANCES:
            raise GPDPError(f"unknown sampler variance {self.sampler_variance!r}; choose one of "
                            f"{', '.join(SAMPLER_VARIANCES)}")
        if self.matmul_precision not in MATMUL_PRECISIONS:
            raise GPDPError(f"unknown matmul precision {self.matmul_precision!r}; choose one of "
                            f"{', '.join(MATMUL_PRECISIONS)}")
        if self.schedule not in SCHEDULES:
            raise GPDPError(f"unknown schedule {self.schedule!r}; choose one of {', '.join(SCHEDULES)}")
        if self.num_diffusion_steps < 1:
            raise GPDPError("num_diffusion_steps must be >= 1")
        if self.batch_size < 1 or not self.hidden or min(self.hidden) < 1:
            raise GPDPError("batch_size and every hidden width must be >= 1")

    def resolved(self):
        """This config with `matmul_precision` 'auto' replaced by what it means on this machine."""
        from dataclasses import replace

        from gpdp.kernels import resolve_precision

        return replace(self, matmul_precision=resolve_precision(self.matmul_precision))

    @classmethod
    def from_dict(cls, d: dict):
        """The configuration stored in a checkpoint; unknown fields (a newer gpdp) are a CheckpointError."""
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise CheckpointError(f"checkpoint config has fields this gpdp does not know: {sorted(unknown)}")
        d = dict(d)
        # agents saved before the option existed were trained with float32 matmuls, whatever the default is now
        d.setdefault("matmul_precision", "float32")
        if "hidden" in d:
            d["hidden"] = tuple(d["hidden"])
        return cls(**d)


def agent_header(kind: str, config, dataset: OfflineDataset, trained_steps: int, seed: int,
                 dataset_path: str | None, run_history: Any = None, dataset_hash: str | None = None) -> dict:
    """The checkpoint header every diffusion agent writes beside its parameters (final or snapshot)."""
    from gpdp.checkpoint import provenance
    from gpdp.training import action_bounds

    action_dim = dataset.actions.shape[1]
    low, high = action_bounds(dataset)
    return {"kind": kind, "env_id": dataset.metadata.get("env_id"), "obs_dim": dataset.observations.shape[1],
            "action_dim": action_dim,
            "action_low": low.tolist(), "action_high": high.tolist(),
            "config": asdict(config), "trained_steps": int(trained_steps), "seed": seed,
            "dataset_hash": dataset_hash or dataset.content_hash(), "dataset_path": dataset_path,
            "provenance": provenance(), "run_history": run_history}



def snapshot_dir(out: str | Path, step: int) -> Path:
    """Where a run in `out` keeps its snapshot after `step` updates (`snapshots/step-0050000/`)."""
    return Path(out) / "snapshots" / f"step-{step:07d}"

def snapshot_saver(kind: str, config, dataset: OfflineDataset, out: Path, seed: int, dataset_path: str | None,
                   acting_params):
    """on_snapshot callback for run_training: `out/snapshots/step-N/agent.*`, loadable like a finished agent
    (without guidance: `gpdp train gpdp --refit-guidance --out out/snapshots/step-N` fits it)."""
    import jax

    from gpdp.checkpoint import save_params

    dataset_hash = dataset.content_hash()

    def save(state, step: int) -> None:
        header = agent_header(kind, config, dataset, step, seed, dataset_path, dataset_hash=dataset_hash)
        save_params(snapshot_dir(out, step), "agent", jax.device_get(acting_params(state)), header)

    return save
