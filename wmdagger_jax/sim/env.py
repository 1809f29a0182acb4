"""The MJX environment contract (as MuJoCo Playground): pure `reset(rng)` / `step(state, action)`.

A floating two-finger gripper: body "hand" (free joint, gravity-compensated) welded to the mocap
body "hand_target"; the hand's frame is the tool centre point (TCP), the end-effector pose of the
project (docs/DESIGN.md). An action `[t(3), q(4), g(1)]` is the target TCP pose (world, metres, quaternion
w,x,y,z) and opening g in [0, 1] (1 open). Each control step moves the mocap towards the target, at
most `max_speed` m/s and `max_ang_speed` rad/s, interpolated linearly over the physics substeps
(`lax.scan`); the weld (time constant 10 ms) pulls the hand after it, so the hand reaches the
commanded pose within ~1 mm once it settles; the fingers are position actuators. (A kinematic mocap
hand would be exact, but MJX's kinematics does not move a mocap body's children, so its fingers and
camera would stay behind: measured, hence the weld.)

The camera is fixed on the hand: `hand_eye` [4, 4] is the TCP-from-camera transform in the OpenCV
convention and `K` its pinhole intrinsics, so `geometry.camera_pose(action_to_matrix(a), hand_eye)`
is the camera of the image that follows action a. Batch envs with `jax.vmap(env.reset)` /
`jax.vmap(env.step)`; everything is jit-able and shape-static.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from wmdagger_jax import geometry
from wmdagger_jax.sim import render as sim_render
from wmdagger_jax.sim import tasks as sim_tasks
from wmdagger_jax.sim.mujoco_import import mjx

FINGER_RANGE = 0.04  # metres of travel per finger (fully open)
SIM_STATE_KEYS = ("qpos", "qvel", "mocap_pos", "mocap_quat", "ctrl", "qacc_warmstart", "time")


@struct.dataclass
class State:
  data: mjx.Data
  obs: dict        # "image" uint8 [H, W, 3] (if rendering), "pose" f32 [7], "gripper" f32 []
  reward: jax.Array
  done: jax.Array
  metrics: dict
  info: dict       # "step" int32, "success" bool (ever succeeded), "task": task-specific privileged state


# --------------------------------------------------------------------------------------------------
# Quaternion helpers (w, x, y, z), jnp, used inside jitted code: geometry.py's, under the short names
# the tasks use.

quat_mul = geometry.quat_multiply
quat_conj = geometry.quat_conjugate
quat_to_rotvec = geometry.quat_to_axis_angle  # angle in [0, pi]
rotvec_to_quat = geometry.axis_angle_to_quat
quat_to_mat = geometry.quat_to_matrix


def yaw_down_quat(yaw):
  """TCP orientation pointing the fingers down (-z world), rotated by `yaw` rad about world z."""
  down = jnp.array([0.0, 1.0, 0.0, 0.0])
  zq = jnp.stack([jnp.cos(yaw / 2), 0.0 * yaw, 0.0 * yaw, jnp.sin(yaw / 2)], -1)
  return quat_mul(zq, down)


def clip_norm(v, max_norm):
  n = jnp.linalg.norm(v, axis=-1, keepdims=True)
  return v * jnp.minimum(1.0, max_norm / jnp.maximum(n, 1e-9))


def grasp_flags(env, d, tcp, q_cur, obj, grasp_yaw, grasp_z, *, rest_z, held_z, held_tol):
  """What a grasping expert's `expert_phase` reads (pick_place, insert), from the state alone:
  {"closed": gripper commanded closed, "xy": TCP-object horizontal distance, "grasped": the object
  between the closed fingers (within 15 mm laterally, the TCP within held_tol of height held_z),
  "at_grasp": at the grasp pose (8 mm laterally, 6 mm of grasp_z, turned to grasp_yaw within 0.05 rad)
  with the object still resting on the table (centre below rest_z + 5 mm)}."""
  xy = jnp.linalg.norm(tcp[:2] - obj[:2])
  grasped = env.gripper_blocked(d) & (xy < 0.015) & (jnp.abs(tcp[2] - held_z) < held_tol)
  to_grasp = quat_mul(quat_conj(q_cur), yaw_down_quat(grasp_yaw))
  turned = jnp.linalg.norm(quat_to_rotvec(to_grasp)) < 0.05
  at_grasp = (xy < 0.008) & (jnp.abs(tcp[2] - grasp_z) < 0.006) & (obj[2] < rest_z + 0.005) & turned
  return {"closed": env.gripper_commanded_closed(d), "xy": xy, "grasped": grasped, "at_grasp": at_grasp}


# --------------------------------------------------------------------------------------------------


WORKSPACE = ((-0.4, -0.4, 0.008), (0.4, 0.4, 0.45))  # default TCP box (lo, hi), metres, world frame


class Env:
  """One task's MJX environment. `task` is a `wmdagger_jax.sim.tasks.Task`."""

  def __init__(self, task, *, image_size=(64, 64), fovy_deg=75.0, control_dt=0.05, substeps=10,
               max_episode_steps=120, render=True, max_speed=0.5, max_ang_speed=3.0,
               workspace=WORKSPACE, ls_iterations: int | None = None):
    """ls_iterations: the Newton solver's line-search cap (None: the scene file's own), for the A/B of
    what the cap costs (bench.py's `sim --ls-iterations`)."""
    if substeps <= 0 or control_dt <= 0:
      raise ValueError(f"substeps={substeps} and control_dt={control_dt} must be positive")
    if ls_iterations is not None and int(ls_iterations) < 1:
      raise ValueError(f"ls_iterations={ls_iterations}: expected a positive integer or None (the scene's own)")
    self.task = task
    self.height, self.width = int(image_size[0]), int(image_size[1])
    self.substeps = int(substeps)
    self.control_dt = float(control_dt)
    self.max_episode_steps = int(max_episode_steps)
    self.do_render = bool(render)
    self.max_speed, self.max_ang_speed = float(max_speed), float(max_ang_speed)
    self.workspace = workspace_box(task, workspace)

    mj = mujoco.MjModel.from_xml_string(task.xml())
    mj.opt.timestep = self.control_dt / self.substeps
    if ls_iterations is not None:
      mj.opt.ls_iterations = int(ls_iterations)
    cam = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_CAMERA, "eye")
    if cam < 0:
      raise ValueError(f"task {task.name!r}: scene has no camera named 'eye'")
    mj.cam_fovy[cam] = fovy_deg
    self.mj_model = mj
    self.model = mjx.put_model(mj)
    self.hand_body = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_BODY, "hand")
    self.hand_mocap = int(mj.body_mocapid[mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_BODY, "hand_target")])
    if self.hand_mocap < 0 or self.hand_body < 0:
      raise ValueError("the scene needs a free body 'hand' and a mocap body 'hand_target'")
    self.hand_qadr = int(mj.jnt_qposadr[mj.body_jntadr[self.hand_body]])
    self.hand_dofadr = int(mj.jnt_dofadr[mj.body_jntadr[self.hand_body]])
    fingers = [mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_JOINT, n) for n in ("finger_l", "finger_r")]
    self.finger_qadr = np.array([mj.jnt_qposadr[j] for j in fingers])
    self.finger_dofadr = np.array([mj.jnt_dofadr[j] for j in fingers])
    self.cam_id = cam
    self.K = sim_render.intrinsics(fovy_deg, self.height, self.width)
    # hand_eye: TCP-from-camera, OpenCV camera axes (R_cv = R_mj @ diag(1, -1, -1)).
    R_mj = np.zeros(9)
    mujoco.mju_quat2Mat(R_mj, mj.cam_quat[cam])
    he = np.eye(4)
    he[:3, :3] = R_mj.reshape(3, 3) @ np.diag([1.0, -1.0, -1.0])
    he[:3, 3] = mj.cam_pos[cam]
    if mj.cam_bodyid[cam] != self.hand_body:
      raise ValueError("camera 'eye' must be mounted on body 'hand'")
    self.hand_eye = he.astype(np.float32)
    self.render_spec = sim_render.make_spec(mj, self.K, self.height, self.width, bodyexclude=())
    self.home_pos = np.array([0.0, 0.0, 0.18], np.float32)
    self._data0 = mjx.make_data(self.model)
    task.setup(self)

  # ------------------------------------------------------------------ geometry the pipeline uses
  @property
  def camera(self):
    """`geometry.pinhole(K, H, W)` of the eye-in-hand camera."""
    return geometry.pinhole(jnp.asarray(self.K, jnp.float32), self.height, self.width)

  def camera_pose(self, data: mjx.Data):
    """World-from-camera [4, 4] (OpenCV axes) of the hand's current pose (kinematics done)."""
    T = jnp.eye(4).at[:3, :3].set(data.xmat[self.hand_body]).at[:3, 3].set(data.xpos[self.hand_body])
    return T @ jnp.asarray(self.hand_eye)

  # ------------------------------------------------------------------ contract
  def reset(self, rng) -> State:
    """rng -> State at step 0 (task randomisation, gripper at its start pose, one frame rendered)."""
    rng, k_task = jax.random.split(rng)
    d = self._data0
    d, task_info = self.task.randomize(self, k_task, d)
    d = self.sync_hand(d)
    d = mjx.forward(self.model, d)
    obs = self.observe(d)
    succ = self.task.success(self, d, task_info)
    info = {"step": jnp.zeros((), jnp.int32), "success": succ, "task": task_info, "rng": rng}
    return State(data=d, obs=obs, reward=succ.astype(jnp.float32), done=succ,
                 metrics={"success": succ.astype(jnp.float32)}, info=info)

  def step(self, state: State, action) -> State:
    """Applies action f32 [8] for one control step (`substeps` physics steps)."""
    d = self.physics_step(state.data, action)
    d = jax.lax.optimization_barrier(d)
    obs = self.observe(d)
    succ_now = self.task.success(self, d, state.info["task"])
    step = state.info["step"] + 1
    success = state.info["success"] | succ_now
    done = success | (step >= self.max_episode_steps)
    info = dict(state.info, step=step, success=success)
    return state.replace(data=d, obs=obs, reward=succ_now.astype(jnp.float32), done=done,
                         metrics={"success": success.astype(jnp.float32)}, info=info)

  def physics_step(self, d: mjx.Data, action) -> mjx.Data:
    action = jnp.asarray(action, jnp.float32)
    t = jnp.clip(action[:3], self.workspace[0], self.workspace[1])
    q = action[3:7] / jnp.maximum(jnp.linalg.norm(action[3:7]), 1e-9)
    g = jnp.clip(action[7], 0.0, 1.0)
    p0, q0 = d.mocap_pos[self.hand_mocap], d.mocap_quat[self.hand_mocap]
    dp = clip_norm(t - p0, self.max_speed * self.control_dt)
    rv = quat_to_rotvec(quat_mul(quat_conj(q0), q))  # in the TCP frame
    rv = clip_norm(rv, self.max_ang_speed * self.control_dt)
    ctrl = d.ctrl.at[:2].set(g * FINGER_RANGE)

    def substep(d, i):
      frac = (i + 1.0) / self.substeps
      pos = p0 + frac * dp
      quat = quat_mul(q0, rotvec_to_quat(frac * rv))
      d = d.replace(mocap_pos=d.mocap_pos.at[self.hand_mocap].set(pos),
                    mocap_quat=d.mocap_quat.at[self.hand_mocap].set(quat), ctrl=ctrl)
      return mjx.step(self.model, d), None

    d, _ = jax.lax.scan(substep, d, jnp.arange(self.substeps, dtype=jnp.float32))
    # kinematics of the final qpos, so observation and replayed sim_state agree exactly
    return mjx.kinematics(self.model, d)

  # ------------------------------------------------------------------ observations
  def sync_hand(self, d: mjx.Data) -> mjx.Data:
    """Puts the hand (free joint) exactly at the mocap pose, at rest."""
    qpos = d.qpos.at[self.hand_qadr:self.hand_qadr + 3].set(d.mocap_pos[self.hand_mocap])
    qpos = qpos.at[self.hand_qadr + 3:self.hand_qadr + 7].set(d.mocap_quat[self.hand_mocap])
    return d.replace(qpos=qpos, qvel=d.qvel.at[self.hand_dofadr:self.hand_dofadr + 6].set(0.0))

  def tcp_pose(self, d: mjx.Data):
    """f32 [7] (t, q) of the TCP: the hand body's pose (kinematics done); q with w >= 0."""
    q = d.xquat[self.hand_body]
    return jnp.concatenate([d.xpos[self.hand_body], jnp.where(q[0] < 0, -q, q)])

  def commanded_pose(self, d: mjx.Data):
    """f32 [7]: the mocap target the hand is welded to (the last action, speed-limited)."""
    return jnp.concatenate([d.mocap_pos[self.hand_mocap], d.mocap_quat[self.hand_mocap]])

  def gripper(self, d: mjx.Data):
    return jnp.clip(jnp.mean(d.qpos[self.finger_qadr]) / FINGER_RANGE, 0.0, 1.0)

  def gripper_commanded_closed(self, d: mjx.Data):
    return d.ctrl[0] < 0.5 * FINGER_RANGE

  def gripper_closing(self, d: mjx.Data):
    """bool: the fingers are commanded closed but still moving (> 5 mm/s): a grasp not yet settled."""
    return self.gripper_commanded_closed(d) & (jnp.max(jnp.abs(d.qvel[self.finger_dofadr])) > 0.005)

  def gripper_blocked(self, d: mjx.Data):
    """bool: commanded closed and stopped open by something between the fingers (> 0.8 mm each;
    closed on nothing they reach 0; on the insert task's 12 mm plate, the thinnest object, 2 mm)."""
    return self.gripper_commanded_closed(d) & (self.gripper(d) > 0.02)

  def render(self, d: mjx.Data, *, rgb=True, depth=False, segmentation=False) -> dict:
    """Eye-in-hand view of data d (kinematics done): see `sim.render.render` for the outputs."""
    T = self.camera_pose(d)
    return sim_render.render(self.model, d, self.render_spec, T[:3, 3], T[:3, :3], rgb=rgb,
                             depth=depth, segmentation=segmentation)

  def observe(self, d: mjx.Data) -> dict:
    obs = {"pose": self.tcp_pose(d), "gripper": self.gripper(d)}
    if self.do_render:
      obs["image"] = self.render(d)["rgb"]
    return obs

  # ------------------------------------------------------------------ exact replay
  def sim_state(self, state: State) -> dict:
    """{name: array} enough to rebuild `state.data` exactly (SIM_STATE_KEYS), the task's privileged
    info ("task_<key>") and the step counter ("step")."""
    out = {k: getattr(state.data, k) for k in SIM_STATE_KEYS}
    out.update({f"task_{k}": v for k, v in state.info["task"].items()})
    out["step"] = state.info["step"]
    return out

  def state_from_sim(self, sim: dict) -> State:
    """Inverse of `sim_state` (one env, unbatched). Jit-able."""
    d = self._data0.replace(**{k: jnp.asarray(sim[k], getattr(self._data0, k).dtype)
                               for k in SIM_STATE_KEYS})
    d = mjx.forward(self.model, d)
    d = d.replace(qacc_warmstart=jnp.asarray(sim["qacc_warmstart"], d.qacc_warmstart.dtype))
    task_info = {k[5:]: jnp.asarray(v, jnp.float32) for k, v in sim.items() if k.startswith("task_")}
    succ = self.task.success(self, d, task_info)
    step = jnp.round(jnp.asarray(sim.get("step", 0))).astype(jnp.int32)
    info = {"step": step, "success": succ, "task": task_info, "rng": jax.random.PRNGKey(0)}
    return State(data=d, obs=self.observe(d), reward=succ.astype(jnp.float32), done=succ,
                 metrics={"success": succ.astype(jnp.float32)}, info=info)

  def replay_from(self, sim_state_at_m: dict, actions) -> dict:
    """Rolls out actions f32 [T, 8] from a saved sim state (one env, unbatched). Jit-able; vmap it
    over counterfactual action sequences. Returns {"image": uint8 [T, H, W, 3] (the frame after each
    action), "pose": f32 [T, 7], "gripper": f32 [T], "success": bool [T]}."""
    s0 = self.state_from_sim(sim_state_at_m)

    def body(s, a):
      s = self.step(s, a)
      out = {"pose": s.obs["pose"], "gripper": s.obs["gripper"], "success": s.info["success"]}
      if self.do_render:
        out["image"] = s.obs["image"]
      return s, out

    _, frames = jax.lax.scan(body, s0, jnp.asarray(actions, jnp.float32))
    return frames


def workspace_box(task, workspace=WORKSPACE) -> np.ndarray:
  """f32 [2, 3] (lo, hi) the box commanded TCP positions are clipped to (metres, world): `workspace`
  with its floor raised or lowered to the task's lowest TCP height (`task.min_z`) where it has one."""
  box = np.array(workspace, np.float32)
  box[0, 2] = getattr(task, "min_z", box[0, 2])
  return box


def make_task(config_sim, task_name: str | None = None, objects: str | None = None):
  """The `Task` of the `sim` config section (config_sim.task unless task_name; pick_place's objects:
  config_sim.objects unless `objects`, e.g. the evaluation's eval.objects)."""
  name = task_name or config_sim.task
  objects = objects or (config_sim.objects if "objects" in config_sim else None)
  task_kw = {"objects": objects} if name == "pick_place" and objects else {}
  return sim_tasks.get_task(name, **task_kw)


def make_env(config_sim, task_name: str | None = None, *, objects: str | None = None, **overrides) -> Env:
  """Env from the `sim` config section (image_size, fovy_deg, control_dt, substeps, max_episode_steps);
  objects: pick_place's object set instead of config_sim.objects (make_task)."""
  kw: dict[str, Any] = dict(image_size=tuple(config_sim.image_size), fovy_deg=config_sim.fovy_deg,
                            control_dt=config_sim.control_dt, substeps=config_sim.substeps,
                            max_episode_steps=config_sim.max_episode_steps)
  kw.update(overrides)
  return Env(make_task(config_sim, task_name, objects), **kw)
