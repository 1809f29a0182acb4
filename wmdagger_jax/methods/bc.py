"""bc: behaviour cloning on the task demos D alone (the paper's Standard BC)."""

from __future__ import annotations

from wmdagger_jax.methods.base import Inputs, Method


def build(inputs: Inputs) -> tuple[list, dict]:
  """D, as it is."""
  return list(inputs.demos), inputs.facts()


METHODS = (Method("bc", label="Standard BC", help="behaviour cloning on the demos D only (the paper's Standard BC)",
                  table="main", build=build,
                  reads=("collect",)),)
