"""dmd: the DMD-style baseline (Diffusion Meets DAgger, Zhang et al. 2024): every recovery frame
generated from ONE real frame and a relative camera pose (baselines/dmd.py: the generator, its
training and its frames)."""

from __future__ import annotations

from wmdagger_jax.methods.base import Inputs, Method

GENERATOR_DIR = "dmd_generator"  # the generator, in the policy stage's directory (rundir.py)


def build(inputs: Inputs) -> tuple[list, dict]:
  from wmdagger_jax.baselines import dmd  # lazy: this registry is read by the config and the CLI, which import no JAX
  return dmd.training_set(inputs)


METHODS = (Method("dmd", label="DMD-style", table="main", build=build, outputs=(GENERATOR_DIR,),
                  help="DMD-style baseline: single-frame novel views from one real frame and a relative pose"),)
