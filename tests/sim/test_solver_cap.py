"""The MJX solver's line-search cap of an Env (`ls_iterations`: the scene file's own unless given).

Under vmap MJX's line search runs every one of its `ls_iterations` in each Newton iteration, whether an
env needs them or not, so the cap is a cost paid on every substep; `Env(ls_iterations=N)` is the A/B of
what it costs (bench.py's `sim --ls-iterations`). Not lowered in the scenes: on push, caps 4-6 left the
expert's episodes equal to the bit but not every play episode (BENCHMARKS.md, 2026-12-25).
"""

import pytest

from wmdagger_jax.sim import env as sim_env
from wmdagger_jax.sim import tasks


def _env(ls_iterations=None):
  return sim_env.Env(tasks.get_task("push"), render=False, max_episode_steps=4, ls_iterations=ls_iterations)


def test_the_cap_is_the_scenes_unless_given_and_must_be_positive():
  scene = _env()
  assert scene.mj_model.opt.ls_iterations == scene.model.opt.ls_iterations == 8  # push.xml's
  capped = _env(4)
  assert capped.mj_model.opt.ls_iterations == capped.model.opt.ls_iterations == 4
  assert capped.mj_model.opt.iterations == scene.mj_model.opt.iterations  # nothing else changes
  for bad in (0, -1):
    with pytest.raises(ValueError, match=f"ls_iterations={bad}: expected a positive integer"):
      _env(bad)
