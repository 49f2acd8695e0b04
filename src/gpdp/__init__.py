"""gpdp: Gaussian Process Diffusion Policy for offline RL under distribution shift (Horprasert et al., IEEE SSP
2025, arXiv 2506.13111), with its baselines (SAC, Diffusion-QL) and the Walker2d actuator-failure protocol.

The public API (`gpdp.api`, each function documented there)::

    load_dataset, collect_dataset            offline datasets (.npz, Minari)
    train_sac, train_gpdp, train_dql         behaviour agent and the offline agents, resumable
    load_policy, evaluate                    shipped or trained policies under the normal / shifted condition
    OfflineDataset, GPDPConfig, DQLConfig, SACConfig, ActuatorFailureConfig, make_env, GPDPError
    Interrupted                              a long step stopped by SIGINT / SIGTERM after its checkpoint

Names are imported on first use, so `import gpdp` (and the `gpdp` command) does not load JAX until needed.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

_EXPORTS = {
    "load_dataset": "gpdp.api", "collect_dataset": "gpdp.api", "train_sac": "gpdp.api", "train_gpdp": "gpdp.api",
    "train_dql": "gpdp.api", "load_policy": "gpdp.api", "evaluate": "gpdp.api",
    "OfflineDataset": "gpdp.data", "GPDPConfig": "gpdp.agents.gpdp", "DQLConfig": "gpdp.agents.diffusion_ql",
    "SACConfig": "gpdp.agents.sac", "ActuatorFailureConfig": "gpdp.envs", "make_env": "gpdp.envs",
    "GPDPError": "gpdp.errors", "Interrupted": "gpdp.interrupt",
}
__all__ = sorted(_EXPORTS) + ["__version__"]


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'gpdp' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
