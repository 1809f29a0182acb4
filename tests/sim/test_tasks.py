"""Success predicates of pick_place, insert and fold on hand-placed states (one small jit per task; the
reset state from sim_cases.reset_inputs, whose compile leaves out the reset's constraint solve, which
no predicate reads: they recompute mjx.forward of the placed state)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mujoco import mjx
from sim_cases import reset_inputs

from wmdagger_jax.sim import env as sim_env
from wmdagger_jax.sim import tasks


def _env(name):
  return sim_env.Env(tasks.get_task(name), image_size=(16, 16), render=False)


def _judge(env, info):
  return jax.jit(lambda d: env.task.success(env, mjx.forward(env.model, d), info))


def test_pick_place_predicate_and_variants():
  env = _env("pick_place")
  data, info = reset_inputs(env, jax.random.PRNGKey(1))
  task = env.task
  assert int(info["variant"]) in (0, 1, 2)  # the default set is "seen"
  judge = _judge(env, info)
  b = np.asarray(info["bin"])
  cases = [((b[0], b[1], 0.03), True), ((b[0] + 0.03, b[1] - 0.03, 0.03), True),
           ((b[0], b[1], 0.10), False),            # held above the bin
           ((b[0] + 0.08, b[1], 0.02), False),     # beside the bin
           ((-0.1, 0.0, 0.02), False)]             # still on the table
  for pos, want in cases:
    assert bool(judge(task.place(env, data, info, jnp.asarray(pos, jnp.float32)))) == want, pos
  with pytest.raises(ValueError, match="objects"):
    tasks.get_task("pick_place", objects="blue")
  unseen = tasks.get_task("pick_place", objects="unseen")
  assert set(unseen.objects.tolist()) == {3, 4}


def test_insert_predicate():
  env = _env("insert")
  data, info = reset_inputs(env, jax.random.PRNGKey(2))
  task = env.task
  judge = _judge(env, info)
  sx, sy, syaw = np.asarray(info["slot"])
  across = np.array([-np.sin(syaw), np.cos(syaw)])
  z_in = 0.008 + 0.03 + 0.0005
  cases = [((sx, sy, z_in), syaw, True), ((sx, sy, z_in), syaw + np.pi, True),  # half turn: same plate
           ((sx, sy, 0.08), syaw, False),                                       # above the slot
           ((sx, sy, z_in), syaw + 0.5, False),                                 # twisted
           ((sx + 0.01 * across[0], sy + 0.01 * across[1], z_in), syaw, False)]  # beside the gap
  for pos, yaw, want in cases:
    d = task.place(env, data, jnp.asarray(pos, jnp.float32), jnp.float32(yaw))
    assert bool(judge(d)) == want, (pos, yaw)


def test_fold_predicate():
  env = _env("fold")
  data, info = reset_inputs(env, jax.random.PRNGKey(3))
  judge = _judge(env, info)
  assert not bool(judge(data))  # flat strip
  mj = env.mj_model
  import mujoco
  adr = {i: mj.jnt_qposadr[mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_JOINT, f"fold{i}")] for i in range(1, 6)}
  for angle, want in [(-3.1, True), (3.1, True), (-1.5, False)]:  # folded at the middle / half-lifted
    d = data.replace(qpos=data.qpos.at[adr[3]].set(angle))
    assert bool(judge(d)) == want, angle
  # folded at seg4 (end segment flipped, but not onto the other half)
  d = data.replace(qpos=data.qpos.at[adr[5]].set(-3.1))
  assert not bool(judge(d))
