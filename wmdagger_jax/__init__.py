"""wmdagger_jax: WM-DAgger (world-model data aggregation for eye-in-hand imitation learning) in JAX."""

__version__ = "0.1.0"
