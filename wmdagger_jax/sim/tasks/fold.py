"""fold: grasp the free end of a cloth strip and fold it over onto the other half (6-DoF).

The strip: 6 box segments on soft hinges (fold.xml), random position and yaw. Success: the end
segment (seg5) lies upside down (its normal pointing down, R_zz < -0.5) with its centre within 4 cm
(xy) of the root segment's centre, i.e. the white half folded onto the blue half. The scripted expert
pinches the end segment across its width, then turns it like a book page: the TCP follows an arc
about the fold line while the hand rotates about the strip's width axis by the same angle (up to
~145 degrees, so the palm stays above the table), and releases. The pinch needs the TCP within
~1 mm of GRASP_Z (fingertips below the segment capsule's equator); expert success over 100 random
initial states: 100/100 (tests/sim/test_expert_slow.py), success after 59 steps on average (max 70).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from wmdagger_jax.sim import env as sim_env
from wmdagger_jax.sim.tasks.base import Task

N = 6
SEG_HALF = np.array([0.02, 0.03, 0.0035], np.float32)
THETA_MAX = 0.8 * np.pi
GRASP_Z = 0.004          # TCP height when pinching the strip (fingertips 2 mm above the table)


def _yaw(q):
  w, x, y, z = q[0], q[1], q[2], q[3]
  return jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


class FoldTask(Task):
  name = "fold"
  min_z = 0.002  # the env's lowest TCP height: the fingers must straddle the 7 mm strip
  play_box = ((-0.18, -0.16, 0.006), (0.22, 0.16, 0.14))

  def setup(self, env):
    mj = env.mj_model
    self.seg_body = np.array([mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_BODY, f"seg{i}") for i in range(N)])
    self.seg_geom = np.array([mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_GEOM, f"seg{i}") for i in range(N)])
    self.root_qadr = self.joint_qpos_adr(env, self.seg_body[0])

  def randomize(self, env, rng, d):
    k = jax.random.split(rng, 4)
    xy = jax.random.uniform(k[0], (2,), minval=jnp.array([-0.16, -0.08]), maxval=jnp.array([-0.08, 0.08]))
    yaw = jax.random.uniform(k[1], (), minval=-0.5, maxval=0.5)
    a = self.root_qadr
    qpos = d.qpos.at[a:a + 3].set(jnp.concatenate([xy, jnp.array([SEG_HALF[2] + 0.0003])]))
    qpos = qpos.at[a + 3:a + 7].set(jnp.stack([jnp.cos(yaw / 2), 0.0, 0.0, jnp.sin(yaw / 2)]))
    qpos = qpos.at[env.finger_qadr].set(sim_env.FINGER_RANGE)
    d = d.replace(qpos=qpos, qvel=jnp.zeros_like(d.qvel))
    d = self.place_hand(env, d, k[2], k[3], sim_env.FINGER_RANGE)
    return d, {"yaw": yaw}

  def segment_centres(self, env, d):
    return d.geom_xpos[self.seg_geom]  # [6, 3]

  def object_pos(self, env, d):
    return self.segment_centres(env, d)[N - 1]

  def success(self, env, d, info):
    c = self.segment_centres(env, d)
    flipped = d.geom_xmat[self.seg_geom[N - 1]][2, 2] < -0.5
    near = jnp.linalg.norm(c[N - 1, :2] - c[0, :2]) < 0.04
    return flipped & near

  def perturb(self, env, rng, d, info, scale):
    a = jax.random.uniform(rng, (), minval=-np.pi, maxval=np.pi)
    qpos = d.qpos.at[self.root_qadr:self.root_qadr + 2].add(scale * jnp.stack([jnp.cos(a), jnp.sin(a)]))
    return d.replace(qpos=qpos)

  # ---------------------------------------------------------------- scripted expert
  def expert_init(self, env, rng, state, noise):
    k = jax.random.split(rng, 4)
    return {"phase": jnp.zeros((), jnp.int32), "timer": jnp.zeros((), jnp.int32),
            "theta": jnp.zeros(()), "centre": jnp.zeros(3), "radius": jnp.zeros(()),
            "way_noise": noise["waypoint"] * jax.random.normal(k[0], (3,)),
            "speed": 1.0 + noise["timing"] * jax.random.uniform(k[1], (), minval=-1.0, maxval=1.0),
            "theta_max": THETA_MAX * (1.0 + 0.05 * jax.random.uniform(k[2], (), minval=-1.0, maxval=1.0)),
            "wait": jnp.round(5 + 2 * noise["timing"] * jax.random.uniform(k[3], (), minval=-1, maxval=1)).astype(jnp.int32)}

  def expert_act(self, env, state, es):
    d = state.data
    cmd = env.commanded_pose(d)
    tcp, q_cur = cmd[:3], cmd[3:]
    c = self.segment_centres(env, d)
    R0 = d.xmat[self.seg_body[0]]
    u = R0[:, 0].at[2].set(0.0)
    u = u / jnp.maximum(jnp.linalg.norm(u), 1e-6)     # strip axis (root -> free end), horizontal
    w = jnp.array([-u[1], u[0], 0.0])                  # width axis (fold axis)
    syaw = jnp.arctan2(u[1], u[0])
    phase, timer = es["phase"], es["timer"]
    end = c[N - 1]
    q_grasp = sim_env.yaw_down_quat(syaw + np.pi / 2)  # fingers (hand x) across the width
    above = jnp.concatenate([end[:2], jnp.array([0.06])]) + es["way_noise"] * jnp.array([0.3, 0.3, 0.3])
    down = jnp.concatenate([end[:2], jnp.array([GRASP_Z])])
    # fold arc about the fold line (seg3's hinge), angle theta, radius = distance to the grasp point
    fold_pt = d.xpos[self.seg_body[3]].at[2].set(GRASP_Z)
    start_arc = (phase == 2) & (timer + 1 >= es["wait"])
    centre = jnp.where(start_arc, fold_pt, es["centre"])
    radius = jnp.where(start_arc, jnp.linalg.norm((tcp - fold_pt)[:2]), es["radius"])
    theta = jnp.where(phase == 3, jnp.minimum(es["theta"] + 1.6 * es["speed"] * env.control_dt, es["theta_max"]),
                      es["theta"])
    arc = centre + radius * (jnp.cos(theta) * u + jnp.sin(theta) * jnp.array([0.0, 0.0, 1.0]))
    q_arc = sim_env.quat_mul(sim_env.rotvec_to_quat(-theta * w), q_grasp)
    up = tcp.at[2].set(jnp.minimum(tcp[2] + 0.03, 0.15))
    pinch = tcp.at[2].set(GRASP_Z)  # keep (or finish) the descent while the fingers close
    # phases: 0 above, 1 down, 2 close, 3 arc, 4 open, 5 up
    way = jnp.select([phase == 0, phase == 1, phase == 2, phase == 3, phase == 5], [above, down, pinch, arc, up], tcp)
    vmax = es["speed"] * jnp.select([phase == 0, phase == 1, phase == 3], [0.3, 0.1, 0.5], 0.1)
    pos = tcp + sim_env.clip_norm(way - tcp, vmax * env.control_dt)
    q_des = jnp.select([phase <= 2, phase == 3], [q_grasp, q_arc], q_cur)
    rv = sim_env.clip_norm(sim_env.quat_to_rotvec(sim_env.quat_mul(sim_env.quat_conj(q_cur), q_des)),
                           2.5 * env.control_dt)
    quat = sim_env.quat_mul(q_cur, sim_env.rotvec_to_quat(rv))
    g = jnp.where((phase <= 1) | (phase >= 4), 1.0, 0.0)
    reached = jnp.linalg.norm(way - pos) < 0.003
    # the pinch height must be exact: with the TCP >= ~1 mm above GRASP_Z the fingertips meet the
    # segment's round collision capsule above its equator and squeeze it into the table (measured:
    # every failed fold had stopped 1.3-3 mm high under the 3 mm tolerance of `reached`)
    at_grasp = jnp.linalg.norm(way - pos) < 3e-4
    aligned = jnp.linalg.norm(rv) < 0.03
    adv = jnp.select([phase == 0, phase == 1, phase == 2, phase == 3, phase == 4],
                     [reached & aligned, at_grasp & aligned, timer + 1 >= es["wait"],
                      (theta >= es["theta_max"]) & reached, timer >= 4], False)
    nxt = jnp.where(adv, jnp.minimum(phase + 1, 5), phase)
    es = dict(es, phase=nxt, timer=jnp.where(adv, 0, timer + 1), theta=theta, centre=centre, radius=radius)
    return jnp.concatenate([pos, quat, g[None]]), es


def make_task(**kwargs):
  return FoldTask(**kwargs)
