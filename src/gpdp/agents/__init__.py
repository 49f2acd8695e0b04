"""Offline agents: GPDP and the Diffusion-QL baseline."""
