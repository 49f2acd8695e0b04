"""gpdp: Gaussian Process Diffusion Policy for offline RL under distribution shift."""

__version__ = "0.1.0"
