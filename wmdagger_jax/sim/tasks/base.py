"""What every task shares: its scene file, the gripper's random start pose, the id lookups of setup."""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import mujoco

from wmdagger_jax.sim import env as sim_env

SCENES = os.path.join(os.path.dirname(__file__), "..", "scenes")


class Task:
  """Base of the tasks (the contract: sim/tasks/__init__.py). Subclasses set `name`, `play_box` (the
  TCP box of play waypoints, metres: (lo [3], hi [3])) and optionally `min_z` (the env's lowest TCP
  height, metres), and implement randomize, success, expert_init, expert_act, perturb and setup."""

  name: str
  play_box: tuple

  def xml(self) -> str:
    """The MJCF scene sim/scenes/<name>.xml."""
    with open(os.path.join(SCENES, f"{self.name}.xml")) as f:
      return f.read()

  @staticmethod
  def body_id(env, name: str) -> int:
    return mujoco.mj_name2id(env.mj_model, mujoco.mjtObj.mjOBJ_BODY, name)

  @staticmethod
  def joint_qpos_adr(env, body: int) -> int:
    """qpos address of the (first) joint of `body`."""
    mj = env.mj_model
    return int(mj.jnt_qposadr[mj.body_jntadr[body]])

  @staticmethod
  def mocap_id(env, body_name: str) -> int:
    return int(env.mj_model.body_mocapid[Task.body_id(env, body_name)])

  @staticmethod
  def place_hand(env, d, k_pos, k_yaw, fingers):
    """The gripper's start: the TCP (and its mocap target) within 3 cm of env.home_pos, fingers down
    turned by a yaw within 0.4 rad, finger actuators at `fingers` (metres of opening per finger)."""
    hand = jnp.asarray(env.home_pos) + jax.random.uniform(k_pos, (3,), minval=-0.03, maxval=0.03)
    yaw = jax.random.uniform(k_yaw, (), minval=-0.4, maxval=0.4)
    return d.replace(mocap_pos=d.mocap_pos.at[env.hand_mocap].set(hand),
                     mocap_quat=d.mocap_quat.at[env.hand_mocap].set(sim_env.yaw_down_quat(yaw)),
                     ctrl=d.ctrl.at[:2].set(fingers))
