"""The agents, one file each: GPDP (`gpdp`), the Diffusion-QL baseline (`diffusion_ql`) and SAC, the behaviour
policy and the SAC-S / SAC-D baselines (`sac`). Each registers its checkpoint kind with `gpdp.checkpoint` when
imported; importing this package registers them all."""

from gpdp.agents import diffusion_ql, gpdp, sac  # noqa: F401  (registration)
