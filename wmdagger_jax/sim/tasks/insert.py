"""insert: grasp a thin upright plate and insert it into a narrow slot (3 mm clearance per side).

Plate 7 x 1.2 x 6 cm standing on the table (random position and yaw); slot of 18 mm gap on a base
(random position and yaw). Success: the plate's centre is inside the gap (|y| < 6 mm and |x| < 2 cm
in the slot frame) with its bottom below 1.5 cm (the walls end at 4.4 cm) and it is upright within
~15 degrees of the slot's orientation. The scripted expert grasps across the plate's thickness, lifts,
turns the hand so that the *plate* (its measured yaw in the hand) lines up with the slot, centres
the plate (not the hand) over the gap and lowers it, then opens.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from wmdagger_jax.sim import env as sim_env
from wmdagger_jax.sim.tasks.base import Task

PLATE_HALF = np.array([0.035, 0.006, 0.03], np.float32)
BASE_TOP = 0.008
GRASP_ABOVE = 0.015      # TCP above the plate centre when grasping, metres
CARRY_Z = 0.13


def _yaw(q):
  """Yaw (rad) of the body x axis of quaternion q [4] (w, x, y, z)."""
  w, x, y, z = q[0], q[1], q[2], q[3]
  return jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def _wrap(a):
  return jnp.mod(a + np.pi, 2 * np.pi) - np.pi


class InsertTask(Task):
  name = "insert"
  play_box = ((-0.18, -0.16, 0.02), (0.2, 0.16, 0.14))

  def setup(self, env):
    self.plate_body = self.body_id(env, "plate")
    self.plate_qadr = self.joint_qpos_adr(env, self.plate_body)
    self.slot_mocap = self.mocap_id(env, "slot")

  def randomize(self, env, rng, d):
    k = jax.random.split(rng, 6)
    xy = jax.random.uniform(k[0], (2,), minval=jnp.array([-0.12, -0.08]), maxval=jnp.array([-0.03, 0.08]))
    yaw = jax.random.uniform(k[1], (), minval=-0.5, maxval=0.5)
    sxy = jax.random.uniform(k[2], (2,), minval=jnp.array([0.1, -0.08]), maxval=jnp.array([0.15, 0.08]))
    syaw = jax.random.uniform(k[3], (), minval=-0.6, maxval=0.6)
    a = self.plate_qadr
    qpos = d.qpos.at[a:a + 3].set(jnp.concatenate([xy, jnp.array([PLATE_HALF[2] + 0.0005])]))
    qpos = qpos.at[a + 3:a + 7].set(jnp.stack([jnp.cos(yaw / 2), 0.0, 0.0, jnp.sin(yaw / 2)]))
    qpos = qpos.at[env.finger_qadr].set(sim_env.FINGER_RANGE)
    d = d.replace(qpos=qpos, qvel=jnp.zeros_like(d.qvel))
    squat = jnp.stack([jnp.cos(syaw / 2), 0.0, 0.0, jnp.sin(syaw / 2)])
    d = d.replace(mocap_pos=d.mocap_pos.at[self.slot_mocap].set(jnp.concatenate([sxy, jnp.zeros(1)])),
                  mocap_quat=d.mocap_quat.at[self.slot_mocap].set(squat))
    d = self.place_hand(env, d, k[4], k[5], sim_env.FINGER_RANGE)
    return d, {"slot": jnp.concatenate([sxy, syaw[None]])}

  def object_pos(self, env, d):
    return d.xpos[self.plate_body]

  def plate_in_slot(self, env, d, info):
    """(local xyz [3] of the plate centre in the slot frame, relative yaw, upright cosine)."""
    p = d.xpos[self.plate_body]
    sx, sy, syaw = info["slot"][0], info["slot"][1], info["slot"][2]
    c, s = jnp.cos(syaw), jnp.sin(syaw)
    dx, dy = p[0] - sx, p[1] - sy
    local = jnp.stack([c * dx + s * dy, -s * dx + c * dy, p[2]])
    R = d.xmat[self.plate_body]
    dyaw = _wrap(jnp.arctan2(R[1, 0], R[0, 0]) - syaw)
    dyaw = jnp.abs(_wrap(2 * dyaw) / 2)  # the plate is symmetric under a half turn
    return local, dyaw, R[2, 2]

  def success(self, env, d, info):
    local, dyaw, up = self.plate_in_slot(env, d, info)
    bottom = local[2] - PLATE_HALF[2]
    return (jnp.abs(local[1]) < 0.006) & (jnp.abs(local[0]) < 0.02) & (bottom < 0.015) & (dyaw < 0.26) & (up > 0.96)

  def place(self, env, d, pos, yaw):
    a = self.plate_qadr
    qpos = d.qpos.at[a:a + 3].set(jnp.asarray(pos, jnp.float32))
    qpos = qpos.at[a + 3:a + 7].set(jnp.stack([jnp.cos(yaw / 2), 0.0, 0.0, jnp.sin(yaw / 2)]))
    return d.replace(qpos=qpos, qvel=jnp.zeros_like(d.qvel))

  def perturb(self, env, rng, d, info, scale):
    a = jax.random.uniform(rng, (), minval=-np.pi, maxval=np.pi)
    p = d.xpos[self.plate_body] + scale * jnp.stack([jnp.cos(a), jnp.sin(a), 0.0])
    return self.place(env, d, p, _yaw(d.xquat[self.plate_body]))

  # ---------------------------------------------------------------- scripted expert
  def expert_init(self, env, rng, state, noise):
    k = jax.random.split(rng, 3)
    return {"phase": jnp.zeros((), jnp.int32), "timer": jnp.zeros((), jnp.int32),
            "way_noise": noise["waypoint"] * jax.random.normal(k[0], (3,)),
            "speed": 1.0 + noise["timing"] * jax.random.uniform(k[1], (), minval=-1.0, maxval=1.0),
            "wait": jnp.round(6 + 3 * noise["timing"] * jax.random.uniform(k[2], (), minval=-1, maxval=1)).astype(jnp.int32)}

  def _expert_geometry(self, env, state, es):
    """What every expert decision reads: the commanded TCP, the plate, the slot and the waypoints."""
    d, info = state.data, state.info["task"]
    cmd = env.commanded_pose(d)
    tcp, q_cur = cmd[:3], cmd[3:]
    p = d.xpos[self.plate_body]
    pyaw = _yaw(d.xquat[self.plate_body])
    hyaw = _yaw(sim_env.quat_mul(q_cur, jnp.array([0.0, 1.0, 0.0, 0.0])))  # undo the "down" flip
    wn = es["way_noise"] * jnp.array([0.5, 0.5, 0.3])
    # grasp: fingers (hand x) across the plate's thickness (plate y)
    gyaw = _wrap(pyaw + np.pi / 2)
    gyaw = jnp.mod(gyaw + np.pi / 2, np.pi) - np.pi / 2
    above = jnp.concatenate([p[:2], jnp.array([0.09])]) + wn
    down = jnp.concatenate([p[:2], (p[2] + GRASP_ABOVE)[None]])
    lift = jnp.concatenate([tcp[:2], jnp.array([CARRY_Z])])
    # carry/insert: move the hand so the plate lands on the slot, turn so plate yaw == slot yaw
    sxy, syaw = info["slot"][:2], info["slot"][2]
    off = p[:2] - tcp[:2]  # plate centre relative to the commanded TCP (held rigidly)
    rel = _wrap(pyaw - hyaw)
    tyaw = _wrap(syaw - rel)
    tyaw = hyaw + jnp.mod(tyaw - hyaw + np.pi / 2, np.pi) - np.pi / 2  # plate symmetric: the nearer turn
    over = jnp.concatenate([sxy - off, jnp.array([CARRY_Z])])
    hover = jnp.concatenate([sxy - off, (tcp[2] - (p[2] - PLATE_HALF[2]) + BASE_TOP + 0.03)[None]])
    insert = jnp.concatenate([sxy - off, (tcp[2] - (p[2] - PLATE_HALF[2]) + BASE_TOP - 0.004)[None]])
    up = jnp.concatenate([tcp[:2], jnp.array([0.12])])
    return dict(tcp=tcp, q_cur=q_cur, p=p, hyaw=hyaw, gyaw=gyaw, tyaw=tyaw, above=above, down=down,
                lift=lift, over=over, hover=hover, insert=insert, up=up)

  def expert_phase(self, env, state, es):
    """The phase the expert's state machine should be in at this state, read from the state alone
    (DAgger's labeller, baselines/dagger.py: under a policy the history-tracked phase cannot go back
    when a grasp fails or the plate is dropped).

    Plate in the slot: up (8) once the gripper is commanded open, else open (7); the plate between
    the closed fingers: keep closing (2) while the fingers still move at the grasp height, insert (6)
    over the gap below the hover height, hover (5) over the gap turned to the slot's yaw, lift (3)
    below the carry height away from the slot, else carry and turn (4); fingers open at the grasp
    pose: close (2); open above the plate and below the approach height: descend (1); anything else
    (a missed or dropped grasp included): approach with the gripper open (0)."""
    geo = self._expert_geometry(env, state, es)
    d, info = state.data, state.info["task"]
    tcp, p = geo["tcp"], geo["p"]
    f = sim_env.grasp_flags(env, d, tcp, geo["q_cur"], p, geo["gyaw"], geo["down"][2],
                            rest_z=PLATE_HALF[2], held_z=geo["down"][2], held_tol=0.015)
    closed, xy, grasped, at_grasp = f["closed"], f["xy"], f["grasped"], f["at_grasp"]
    gap_xy = jnp.linalg.norm(tcp[:2] - geo["over"][:2])
    turned = jnp.abs(_wrap(geo["tyaw"] - geo["hyaw"])) < 0.05
    inside = self.success(env, d, info)
    return jnp.select(
        [inside & ~closed, inside, at_grasp & env.gripper_closing(d),
         grasped & (gap_xy < 0.01) & (tcp[2] < geo["hover"][2] + 0.004), grasped & (gap_xy < 0.004) & turned,
         grasped & (tcp[2] < CARRY_Z - 0.008) & (gap_xy > 0.01), grasped, ~closed & at_grasp,
         ~closed & (xy < 0.012) & (tcp[2] < 0.095)],
        [8, 7, 2, 6, 5, 3, 4, 2, 1], 0).astype(jnp.int32)

  def expert_act(self, env, state, es):
    d, info = state.data, state.info["task"]
    geo = self._expert_geometry(env, state, es)
    tcp, q_cur, hyaw, gyaw, tyaw = (geo[k] for k in ("tcp", "q_cur", "hyaw", "gyaw", "tyaw"))
    above, down, lift, over = geo["above"], geo["down"], geo["lift"], geo["over"]
    hover, insert, up = geo["hover"], geo["insert"], geo["up"]
    phase, timer = es["phase"], es["timer"]
    # phases: 0 above, 1 down, 2 close, 3 lift, 4 carry+turn, 5 hover, 6 insert, 7 open, 8 up
    way = jnp.select([phase == i for i in range(9)],
                     [above, down, tcp, lift, over, hover, insert, tcp, up], tcp)
    vmax = es["speed"] * jnp.select([phase == 0, phase == 1, phase == 3, phase == 4, phase == 5, phase == 6],
                                    [0.3, 0.12, 0.2, 0.25, 0.12, 0.05], 0.1)
    pos = tcp + sim_env.clip_norm(way - tcp, vmax * env.control_dt)
    yaw_des = jnp.select([phase <= 1, (phase >= 4) & (phase <= 6)], [gyaw, tyaw], hyaw)
    q_des = sim_env.yaw_down_quat(yaw_des)
    rv = sim_env.clip_norm(sim_env.quat_to_rotvec(sim_env.quat_mul(sim_env.quat_conj(q_cur), q_des)),
                           1.5 * env.control_dt)
    quat = sim_env.quat_mul(q_cur, sim_env.rotvec_to_quat(rv))
    g = jnp.where((phase <= 1) | (phase >= 7), 1.0, 0.0)
    reached = jnp.linalg.norm(way - pos) < 0.003
    aligned = jnp.linalg.norm(rv) < 0.02
    local, _, _ = self.plate_in_slot(env, d, info)
    inserted = local[2] - PLATE_HALF[2] < BASE_TOP + 0.004
    adv = jnp.select([phase == i for i in range(8)],
                     [reached & aligned, reached & aligned, timer >= es["wait"], reached, reached & aligned,
                      reached & aligned & (timer >= 3), reached | inserted | (timer >= 40), timer >= 4], False)
    nxt = jnp.where(adv, jnp.minimum(phase + 1, 8), phase)
    es = dict(es, phase=nxt, timer=jnp.where(adv, 0, timer + 1))
    return jnp.concatenate([pos, quat, g[None]]), es


def make_task(**kwargs):
  return InsertTask(**kwargs)
