"""The push scene's contact pairs: which MJX evaluates, and what dropping the palm's changes.

MJX has no broadphase: every geom pair that passes the contype / conaffinity / parent filters is a
contact (4 pyramidal constraint rows at condim 3) every substep, touching or not. The palm's 9 pairs
with the particles are dropped by tasks/push.drop_palm_contacts (an A/B, not the default); this checks
the pair lists against a brute-force count and that an expert episode's first steps are the same
without them.
"""

import itertools

import jax
import mujoco
import numpy as np
import pytest
from mujoco.mjx._src import collision_driver

from wmdagger_jax.sim import env as sim_env
from wmdagger_jax.sim import expert, tasks
from wmdagger_jax.sim.tasks import push

B, STEPS = 4, 30
NOISE = {"waypoint": 0.01, "timing": 0.15}


def _names(mj, geoms):
  return {mujoco.mj_id2name(mj, mujoco.mjtObj.mjOBJ_GEOM, g) for g in geoms}


def brute_force_pairs(mj) -> set:
  """Geom-name pairs that pass MuJoCo's filters: contype/conaffinity bits, not one body, not
  parent-child (filterparent), no plane-plane."""
  out = set()
  for g1, g2 in itertools.combinations(range(mj.ngeom), 2):
    b1, b2 = mj.geom_bodyid[g1], mj.geom_bodyid[g2]
    w1, w2 = mj.body_weldid[b1], mj.body_weldid[b2]
    if w1 == w2:
      continue
    p1, p2 = mj.body_weldid[mj.body_parentid[w1]], mj.body_weldid[mj.body_parentid[w2]]
    if w1 != 0 and w2 != 0 and (w1 == p2 or w2 == p1):
      continue
    if mj.geom_type[g1] == mj.geom_type[g2] == mujoco.mjtGeom.mjGEOM_PLANE:
      continue
    if (mj.geom_contype[g1] & mj.geom_conaffinity[g2]) or (mj.geom_contype[g2] & mj.geom_conaffinity[g1]):
      out.add(frozenset(_names(mj, (g1, g2))))
  return out


@pytest.fixture(scope="module")
def envs():
  make = lambda: sim_env.Env(tasks.get_task("push"), render=False, max_episode_steps=STEPS)
  dropped = make()
  push.drop_palm_contacts(dropped)
  return dropped, make()


def test_candidate_pairs_are_table_and_fingers_with_each_particle(envs):
  dropped, default = envs
  particles = [f"p{i}{j}" for i in range(3) for j in range(3)]
  want = {frozenset((a, p)) for a in ("table", "finger_l", "finger_r") for p in particles}
  for env, expected in ((dropped, want), (default, want | {frozenset(("palm", p)) for p in particles})):
    mjx_pairs = {frozenset(_names(env.mj_model, (g1, g2))) for g1, g2, _ in collision_driver.geom_pairs(env.mj_model)}
    assert mjx_pairs == brute_force_pairs(env.mj_model) == expected
    assert env._data0._impl.ncon == len(expected)
    assert env._data0._impl.efc_J.shape[0] == 4 * len(expected) + 6 + 2  # contacts, the weld, finger limits


@pytest.mark.slow  # two MJX expert rollouts compiled: 89 s on 2 CPU cores, for an option that is not the default
def test_dropping_the_palm_pairs_keeps_an_expert_episodes_first_steps(envs):
  """Particles and hand within 1e-4 m over STEPS steps. (Not bit for bit: the constraint arrays'
  sizes change XLA's rounding, and contact-rich pushing amplifies rounding: over full 120-step
  episodes 15 of 64 drifted apart by mm to cm from t >= 24, with the same 64 successes, while the
  palm stayed >= 2.7 cm from every particle, so its rows were never active.)"""
  keys = expert.batch_keys(jax.random.PRNGKey(7), B, B)
  out = []
  for env in envs:
    fn = expert.rollout_fn(env, lambda _, env=env: expert.expert_controller(env, NOISE), STEPS)
    out.append(expert.run_keys(fn, keys, B))
  (a, b), adr = out, envs[0].task.particle_qadr.reshape(-1)
  assert np.isfinite(a["sim_state"]["qpos"]).all()
  np.testing.assert_allclose(a["sim_state"]["qpos"][..., adr], b["sim_state"]["qpos"][..., adr], atol=1e-4, rtol=0)
  np.testing.assert_allclose(a["pose"][..., :3], b["pose"][..., :3], atol=1e-4, rtol=0)
  # the palm box (hand frame) never came within 1 cm of a particle's surface
  mj = envs[1].mj_model
  palm = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_GEOM, "palm")
  parts = b["sim_state"]["qpos"][..., adr].reshape(B, STEPS, 9, 3) + envs[1].task.rest
  for pose, p in zip(b["pose"].reshape(-1, 7), parts.reshape(-1, 9, 3)):
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, pose[3:].astype(np.float64))
    rel = (p - pose[:3]) @ R.reshape(3, 3) - mj.geom_pos[palm]  # particle centres in the palm's frame
    gap = np.linalg.norm(np.maximum(np.abs(rel) - mj.geom_size[palm], 0.0), axis=-1) - push.RADIUS
    assert gap.min() > 0.01
