"""The env contract, the renderer and the camera geometry on the push scene (fast: one env module).

Compiles a handful of programs once per module on few envs (docs/simulation.md: CPU compile ~10-60 s).
"""

import ctypes.util
import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx
from sim_cases import INPUT_KEYS, reset_inputs

from wmdagger_jax import geometry
from wmdagger_jax.sim import env as sim_env
from wmdagger_jax.sim import expert, tasks

H = W = 32
B = 4
STEPS = 70


@pytest.fixture(scope="module")
def env():
  return sim_env.Env(tasks.get_task("push"), image_size=(H, W), max_episode_steps=STEPS)


@pytest.fixture(scope="module")
def expert_traj(env):
  """One compiled expert rollout of B envs (shared by several tests)."""
  fn = expert.rollout_fn(env, lambda _: expert.expert_controller(env, {"waypoint": 0.01, "timing": 0.15}), STEPS)
  return expert.run_batches(fn, jax.random.PRNGKey(3), B, B)


def test_rollout_shapes_no_nan(env, expert_traj):
  t = expert_traj
  assert t["image"].shape == (B, STEPS, H, W, 3) and t["image"].dtype == np.uint8
  assert t["pose"].shape == (B, STEPS, 7) and t["action"].shape == (B, STEPS, 8)
  for k, v in t["sim_state"].items():
    assert np.isfinite(v).all(), k
  assert np.isfinite(t["pose"]).all()
  np.testing.assert_allclose(np.linalg.norm(t["pose"][..., 3:], axis=-1), 1.0, atol=1e-4)
  # the camera moves: consecutive frames differ while the gripper travels
  assert np.abs(np.diff(t["image"][:, :10].astype(int), axis=1)).mean() > 1.0


def test_expert_succeeds_fast(expert_traj):
  assert expert_traj["success"][:, -1].sum() >= B - 1


@pytest.fixture(scope="module")
def replay(env):
  """jit(env.replay_from), one compile for the tests that replay STEPS - 15 actions from a saved state."""
  return jax.jit(env.replay_from)


def test_hand_follows_action_and_camera_matches_geometry(env, expert_traj, replay):
  """After the gripper settles, obs pose == commanded action pose, and the env camera pose ==
  geometry.camera_pose(action_to_matrix(pose), hand_eye) == MuJoCo's camera of the same state.
  (Settling: the action of step 20 held from step 20's state by the replay program test_replay_from
  compiles, env.step inside; the cameras: step 20's saved state, kinematics only.)"""
  a = expert_traj["action"][0, 20].copy()
  sim = {k: v[0, 20] for k, v in expert_traj["sim_state"].items()}
  fr = replay(sim, np.repeat(a[None], STEPS - 15, 0))
  pose = np.asarray(fr["pose"])[5]  # after 6 steps of a
  np.testing.assert_allclose(pose[:3], a[:3], atol=1.5e-3)
  assert abs(abs(np.dot(pose[3:], a[3:7] / np.linalg.norm(a[3:7]))) - 1) < 1e-4
  settled = geometry.camera_pose(geometry.action_to_matrix(jnp.asarray(np.append(pose, a[7]))), jnp.asarray(env.hand_eye))
  T_geo = np.asarray(geometry.camera_pose(geometry.action_to_matrix(jnp.asarray(a)), jnp.asarray(env.hand_eye)))
  np.testing.assert_allclose(np.asarray(settled), T_geo, atol=2e-3)
  # env.camera_pose of a state (its kinematics) against geometry's of its observed pose
  d = mjx.make_data(env.model).replace(**{k: jnp.asarray(sim[k]) for k in INPUT_KEYS})
  T_env = np.asarray(jax.jit(lambda d: env.camera_pose(mjx.kinematics(env.model, d)))(d))
  pose20 = jnp.asarray(np.append(expert_traj["pose"][0, 20], 0.0))
  np.testing.assert_allclose(T_env, np.asarray(geometry.camera_pose(geometry.action_to_matrix(pose20),
                                                                     jnp.asarray(env.hand_eye))), atol=1e-4)
  # and MuJoCo's own camera (mujoco.mj_forward of the same state) agrees, axes flipped to OpenCV
  mj, d = env.mj_model, mujoco.MjData(env.mj_model)
  d.qpos[:], d.mocap_pos[:], d.mocap_quat[:] = sim["qpos"], sim["mocap_pos"], sim["mocap_quat"]
  mujoco.mj_forward(mj, d)
  R_cv = d.cam_xmat[env.cam_id].reshape(3, 3) @ np.diag([1.0, -1.0, -1.0])
  np.testing.assert_allclose(R_cv, T_env[:3, :3], atol=1e-4)
  np.testing.assert_allclose(d.cam_xpos[env.cam_id], T_env[:3, 3], atol=1e-4)


def test_replay_from_reproduces_episode(env, expert_traj, replay):
  m, b = 15, 1
  sim = {k: v[b, m] for k, v in expert_traj["sim_state"].items()}
  fr = replay(sim, expert_traj["action"][b, m:])
  np.testing.assert_allclose(np.asarray(fr["pose"])[:-1], expert_traj["pose"][b, m + 1:], atol=2e-4)
  diff = np.abs(np.asarray(fr["image"])[:-1].astype(int) - expert_traj["image"][b, m + 1:].astype(int))
  assert (diff > 8).mean() < 0.002
  assert bool(np.asarray(fr["success"])[-1]) == bool(expert_traj["success"][b, -1])


def test_success_predicate_hand_placed(env):
  task = env.task
  data, info = reset_inputs(env, jax.random.PRNGKey(0))  # no constraint solve: pred runs mjx.forward
  goal = np.asarray(info["goal"])
  pred = jax.jit(lambda d: task.success(env, mujoco_forward(env, d), info))
  for offset, want in [((0, 0), True), ((0.03, -0.02), True), ((0.045, 0), False), ((0, -0.06), False),
                       ((0.2, 0.1), False)]:
    d = task.place(env, data, jnp.asarray(goal + np.array(offset)), 0.3)
    assert bool(pred(d)) == want, (offset, want)


def mujoco_forward(env, d):
  return mjx.forward(env.model, d)


def test_render_matches_mujoco_renderer(env):
  """Same camera, same state: depth and segmentation against mujoco.Renderer (OSMesa)."""
  os.environ.setdefault("MUJOCO_GL", "osmesa")
  os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
  # Without the library, mujoco.Renderer's GLContext fails half-built and its __del__ raises later
  # (pytest's unraisable-exception warning): skip before building one.
  if os.environ["MUJOCO_GL"] == "osmesa" and ctypes.util.find_library("OSMesa") is None:
    pytest.skip("mujoco.Renderer unavailable: no libOSMesa on this machine")
  try:
    r = mujoco.Renderer(env.mj_model, H, W)
  except Exception as e:  # no GL here: nothing to compare with
    pytest.skip(f"mujoco.Renderer unavailable: {e}")
  s = jax.jit(env.reset)(jax.random.PRNGKey(11))  # the hand above the table, the bag and zone in view
  sim = {k: np.asarray(v) for k, v in env.sim_state(s).items()}
  out = jax.jit(lambda d: env.render(d, rgb=True, depth=True, segmentation=True))(s.data)
  mj, d = env.mj_model, mujoco.MjData(env.mj_model)
  d.qpos[:], d.mocap_pos[:], d.mocap_quat[:] = sim["qpos"], sim["mocap_pos"], sim["mocap_quat"]
  mujoco.mj_forward(mj, d)
  try:
    r.update_scene(d, camera="eye")
    r.enable_depth_rendering()
    depth_ref = r.render().copy()
    r.disable_depth_rendering()
    r.enable_segmentation_rendering()
    seg_ref = r.render()[..., 0].copy()  # geom ids (objtype in [..., 1])
    r.disable_segmentation_rendering()
  finally:
    r.close()  # its GL context freed here, not left to the garbage collector
  depth = np.asarray(out["depth"])
  seg = np.asarray(out["segmentation"])
  hit = seg >= 0
  assert len(np.unique(seg[hit])) >= 3  # table, bag particles, target zone / fingers
  agree = (seg == seg_ref)
  assert agree.mean() > 0.97, agree.mean()
  both = hit & agree
  np.testing.assert_allclose(np.median(np.abs(depth[both] - depth_ref[both])), 0.0, atol=1e-3)
  assert (np.abs(depth[both] - depth_ref[both]) < 5e-3).mean() > 0.98


def test_synthesis_workspace_is_the_envs_box(env):
  """synthesis.workspace = "sim" gives the box the env clips commands to, without building an env:
  push's default box, and fold's with the floor at its min_z (2 mm)."""
  from wmdagger_jax import config as wm_config
  from wmdagger_jax.aggregation import synthesis as synthesize
  cfg = wm_config.base_config()
  sim_demos = [{"sim_state": {"t": np.zeros(1)}}]
  np.testing.assert_array_equal(np.asarray(synthesize.plan_workspace(cfg, sim_demos)), env.workspace)
  cfg.sim.task = "fold"
  lo, hi = synthesize.plan_workspace(cfg, sim_demos)
  assert lo == pytest.approx((-0.4, -0.4, 0.002)) and hi == pytest.approx((0.4, 0.4, 0.45))
  assert synthesize.plan_workspace(cfg, [{"image": None}]) is None  # not sim data: no box


def test_goal_coverage_recomputes_push_resets(env):
  """bench/goal_coverage.py recomputes push's initial states from the reset keys alone: its goals equal
  env.reset's task goal and its bag centres the bag's mean particle position at reset, for the
  evaluation's own keys (sim/evaluate.episode_keys)."""
  import pathlib
  import sys
  sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2] / "bench"))
  import goal_coverage  # noqa: PLC0415
  from wmdagger_jax.sim import evaluate  # noqa: PLC0415
  keys = evaluate.episode_keys(12345, B)
  s = jax.jit(jax.vmap(env.reset))(keys)  # one program: the reset traced eagerly op by op took minutes
  draws = goal_coverage.push_draws(keys)
  np.testing.assert_allclose(draws["goal"], np.asarray(s.info["task"]["goal"]), atol=1e-6)
  centre = np.asarray(jax.vmap(lambda d: env.task.object_xy(env, d))(s.data))
  np.testing.assert_allclose(draws["centre"], centre, atol=1e-4)
  assert np.ptp(draws["angle"]) > 0.1  # distinct episodes


def test_object_classes_of_a_rendered_frame_are_its_segmentation(env):
  """aggregation/objects.label_map of the renderer's rgb against the class of each pixel's geom in the
  renderer's own segmentation (its albedo's palette entry; the sky none): the bag and the target zone
  where the renderer drew them, whatever their shading."""
  from wmdagger_jax.aggregation import objects
  classes = objects.colour_classes(env.mj_model)
  data, _ = reset_inputs(env, jax.random.PRNGKey(11))  # the bag and the zone in view
  out = jax.jit(lambda d: env.render(mjx.kinematics(env.model, d), rgb=True, segmentation=True))(data)
  rgb, seg = np.asarray(out["rgb"]), np.asarray(out["segmentation"])
  entry = [int(np.argmin(np.abs(classes.palette - np.round(rgba[:3], 6)).sum(-1))) for rgba in env.mj_model.geom_rgba]
  want = np.where(seg >= 0, classes.label[np.asarray(entry)][np.maximum(seg, 0)], 0)
  got = objects.label_map(rgb, classes)
  for c in (1, 2):
    assert (want == c).sum() >= 5, (classes.names, c)  # both objects in this view
  assert (got == want).mean() > 0.99, (got == want).mean()
