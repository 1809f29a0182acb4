"""Helpers of the sim tests (tests/sim/): a reset state without the reset's constraint solve."""

import jax
from mujoco import mjx

from wmdagger_jax.sim import env as sim_env

# the fields of mjx.Data that the tests' predicates and placements start from (SIM_STATE_KEYS less the
# solver's warm start, which only the constraint solve reads)
INPUT_KEYS = tuple(k for k in sim_env.SIM_STATE_KEYS if k != "qacc_warmstart")


def reset_inputs(env, key):
  """(data, task info) of env.reset(key), computed by env.reset under jit, with the data rebuilt from
  its INPUT_KEYS on a blank mjx.Data (kinematics not done: callers run mjx.forward, e.g. inside a
  success predicate). Returning only these fields lets XLA drop the reset's forward dynamics (the
  constraint solve) from the program: ~3 s to compile on 2 CPU cores instead of ~15 s."""
  fields, info = jax.jit(lambda k: (lambda s: ({f: getattr(s.data, f) for f in INPUT_KEYS}, s.info["task"]))(
      env.reset(k)))(key)
  return mjx.make_data(env.model).replace(**fields), info
