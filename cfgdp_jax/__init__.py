"""cfgdp_jax: CFG-DP, Diffusion Policy and ACT in pure JAX, with an MJX ratchet-screwing task."""

__version__ = "0.1.0"
