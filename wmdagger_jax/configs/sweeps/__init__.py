"""Sweep files (`python -m wmdagger_jax.sweep --sweep sweeps/NAME:VARIANT`) and the ablations run config."""
