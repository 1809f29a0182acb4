"""pick_place: reach, grasp, lift and drop a rigid object into a bin. 5 object variants.

Variants (shape, size, colour): 0 red cube, 1 blue bar, 2 green capsule (seen); 3 yellow sphere,
4 purple flat box (unseen). `make_task(objects="seen"|"unseen"|"all")` picks the set an episode
draws from; unused variants stay parked off the table. Success: the object's centre lies inside the
bin (|dx|, |dy| < 0.055 m of the bin centre) below the wall tops (z < 0.045 m). The scripted expert
(privileged object pose) aligns the fingers with the object's narrow axis, descends, closes, lifts,
carries the object over the bin and opens. Expert success over 100 random initial states
(PRNGKey(123), tests/sim/test_expert_slow.py): seen 100/100, unseen 99/100 (the failure: a flat box
shot out of the closing fingers).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from wmdagger_jax.sim import env as sim_env
from wmdagger_jax.sim.tasks.base import Task

NAMES = ("cube", "bar", "capsule", "sphere", "flat_box")
SEEN, UNSEEN = (0, 1, 2), (3, 4)
REST_Z = np.array([0.02, 0.02, 0.016, 0.02, 0.015], np.float32)     # centre height at rest, metres
GRASP_YAW = np.array([0.0, 0.0, np.pi / 2, 0.0, np.pi / 2], np.float32)  # finger axis in object frame
BIN_HALF = 0.055
LIFT_Z, CARRY_Z = 0.11, 0.11


class PickPlaceTask(Task):
  name = "pick_place"
  play_box = ((-0.18, -0.16, 0.012), (0.2, 0.16, 0.14))

  def __init__(self, objects: str = "seen"):
    sets = {"seen": SEEN, "unseen": UNSEEN, "all": SEEN + UNSEEN}
    if objects not in sets:
      raise ValueError(f"pick_place objects={objects!r}; expected one of {sorted(sets)}")
    self.objects = np.asarray(sets[objects], np.int32)

  def setup(self, env):
    mj = env.mj_model
    self.obj_body = np.array([mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_BODY, f"obj{i}") for i in range(5)])
    self.obj_qadr = np.array([mj.jnt_qposadr[mj.body_jntadr[b]] for b in self.obj_body])
    self.obj_dadr = np.array([mj.jnt_dofadr[mj.body_jntadr[b]] for b in self.obj_body])
    self.park = np.asarray(mj.body_pos[self.obj_body], np.float32)
    self.bin_mocap = self.mocap_id(env, "bin")

  def randomize(self, env, rng, d):
    k = jax.random.split(rng, 6)
    var = jax.random.choice(k[0], jnp.asarray(self.objects))
    xy = jax.random.uniform(k[1], (2,), minval=jnp.array([-0.12, -0.1]), maxval=jnp.array([0.0, 0.1]))
    yaw = jax.random.uniform(k[2], (), minval=-np.pi / 2, maxval=np.pi / 2)
    bin_xy = jax.random.uniform(k[3], (2,), minval=jnp.array([0.09, -0.1]), maxval=jnp.array([0.15, 0.1]))
    qpos = d.qpos
    for i in range(5):  # static loop over variants: the chosen one on the table, the others parked
      on = var == i
      pos = jnp.where(on, jnp.concatenate([xy, jnp.array([REST_Z[i] + 0.001])]), jnp.asarray(self.park[i]))
      quat = jnp.where(on, jnp.stack([jnp.cos(yaw / 2), 0.0, 0.0, jnp.sin(yaw / 2)]), jnp.array([1.0, 0, 0, 0]))
      a = self.obj_qadr[i]
      qpos = qpos.at[a:a + 3].set(pos).at[a + 3:a + 7].set(quat)
    qpos = qpos.at[env.finger_qadr].set(FINGER_OPEN)
    d = d.replace(qpos=qpos, qvel=jnp.zeros_like(d.qvel))
    d = d.replace(mocap_pos=d.mocap_pos.at[self.bin_mocap].set(jnp.concatenate([bin_xy, jnp.zeros(1)])))
    d = self.place_hand(env, d, k[4], k[5], FINGER_OPEN)
    return d, {"variant": var.astype(jnp.float32), "bin": bin_xy}

  def _var(self, info):
    return jnp.round(info["variant"]).astype(jnp.int32)

  def object_pos(self, env, d, info=None):
    """f32 [3]: the active object's centre (the one on the table: lowest x distance to origin)."""
    xs = d.xpos[self.obj_body]  # [5, 3]
    i = jnp.argmin(jnp.linalg.norm(xs[:, :2], axis=-1)) if info is None else self._var(info)
    return xs[i]

  def object_quat(self, env, d, info):
    return d.xquat[self.obj_body][self._var(info)]

  def success(self, env, d, info):
    p = self.object_pos(env, d, info)
    inside = jnp.all(jnp.abs(p[:2] - info["bin"]) < BIN_HALF)
    return inside & (p[2] < 0.045) & (p[2] > 0.0)

  def place(self, env, d, info, pos, quat=(1.0, 0.0, 0.0, 0.0)):
    """Puts the active object at pos [3] (world) with orientation quat, at rest."""
    qpos = d.qpos
    for i in range(5):
      a = self.obj_qadr[i]
      on = self._var(info) == i
      qpos = qpos.at[a:a + 3].set(jnp.where(on, jnp.asarray(pos), qpos[a:a + 3]))
      qpos = qpos.at[a + 3:a + 7].set(jnp.where(on, jnp.asarray(quat), qpos[a + 3:a + 7]))
    return d.replace(qpos=qpos, qvel=jnp.zeros_like(d.qvel))

  def perturb(self, env, rng, d, info, scale):
    a = jax.random.uniform(rng, (), minval=-np.pi, maxval=np.pi)
    p = self.object_pos(env, d, info) + scale * jnp.stack([jnp.cos(a), jnp.sin(a), 0.0])
    return self.place(env, d, info, p, self.object_quat(env, d, info))

  # ---------------------------------------------------------------- scripted expert
  def expert_init(self, env, rng, state, noise):
    k = jax.random.split(rng, 4)
    return {"phase": jnp.zeros((), jnp.int32), "timer": jnp.zeros((), jnp.int32),
            "way_noise": noise["waypoint"] * jax.random.normal(k[0], (3,)),
            "drop_noise": noise["waypoint"] * jax.random.normal(k[1], (2,)),
            "speed": 1.0 + noise["timing"] * jax.random.uniform(k[2], (), minval=-1.0, maxval=1.0),
            "wait": jnp.round(6 + 3 * noise["timing"] * jax.random.uniform(k[3], (), minval=-1, maxval=1)).astype(jnp.int32)}

  def _expert_geometry(self, env, state, es):
    """What every expert decision reads: the commanded TCP, the object and the phases' waypoints."""
    d, info = state.data, state.info["task"]
    cmd = env.commanded_pose(d)
    tcp, q_cur = cmd[:3], cmd[3:]
    var = self._var(info)
    p = self.object_pos(env, d, info)
    oq = self.object_quat(env, d, info)
    oyaw = 2.0 * jnp.arctan2(oq[3], oq[0])  # objects stay upright before the grasp
    gyaw = oyaw + jnp.asarray(GRASP_YAW)[var]
    gyaw = jnp.mod(gyaw + np.pi / 2, np.pi) - np.pi / 2  # symmetric grasp: the nearest of yaw, yaw + pi
    wn = es["way_noise"] * jnp.array([0.5, 0.5, 0.3])
    above = jnp.concatenate([p[:2], jnp.array([0.07])]) + wn
    grasp_z = jnp.maximum(jnp.asarray(REST_Z)[var] - 0.008, 0.01)
    down = jnp.concatenate([p[:2] + wn[:2] * 0.2, grasp_z[None]])
    lift = jnp.concatenate([tcp[:2], jnp.array([LIFT_Z])])
    over = jnp.concatenate([info["bin"] + es["drop_noise"] * 0.5, jnp.array([CARRY_Z])])
    return dict(tcp=tcp, q_cur=q_cur, p=p, gyaw=gyaw, above=above, down=down, lift=lift, over=over)

  def expert_phase(self, env, state, es):
    """The phase the expert's state machine should be in at this state, read from the state alone
    (DAgger's labeller, baselines/dagger.py: under a policy the history-tracked phase cannot go back
    when a grasp fails or the object is dropped).

    Object in the bin: hold (6) once the gripper is commanded open, else open (5); the object between
    the closed fingers: open (5) at the drop point, keep closing (2) while the fingers still move at
    the grasp height, lift (3) while below the carry height away from the bin, else carry (4); fingers
    open at the grasp pose: close (2); open above the object and below the approach height: descend
    (1); anything else (a missed or dropped grasp included): approach with the gripper open (0)."""
    geo = self._expert_geometry(env, state, es)
    d, info = state.data, state.info["task"]
    tcp, p = geo["tcp"], geo["p"]
    f = sim_env.grasp_flags(env, d, tcp, geo["q_cur"], p, geo["gyaw"], geo["down"][2],
                            rest_z=jnp.asarray(REST_Z)[self._var(info)], held_z=p[2], held_tol=0.03)
    closed, xy, grasped, at_grasp = f["closed"], f["xy"], f["grasped"], f["at_grasp"]
    at_over = jnp.linalg.norm(tcp - geo["over"]) < 0.006
    far = jnp.linalg.norm(tcp[:2] - geo["over"][:2]) > 0.01
    inside = self.success(env, d, info)
    released = ~closed & (jnp.linalg.norm(tcp - geo["over"]) < 0.02)  # opened over the bin: falling in
    return jnp.select(
        [(inside | released) & ~closed, inside | (grasped & at_over), at_grasp & env.gripper_closing(d),
         grasped & (tcp[2] < LIFT_Z - 0.008) & far, grasped, ~closed & at_grasp,
         ~closed & (xy < 0.012) & (tcp[2] < 0.075)],
        [6, 5, 2, 3, 4, 2, 1], 0).astype(jnp.int32)

  def expert_act(self, env, state, es):
    geo = self._expert_geometry(env, state, es)
    tcp, q_cur, gyaw = geo["tcp"], geo["q_cur"], geo["gyaw"]
    above, down, lift, over = geo["above"], geo["down"], geo["lift"], geo["over"]
    phase, timer = es["phase"], es["timer"]
    # phases: 0 above, 1 down, 2 close, 3 lift, 4 carry, 5 open, 6 hold
    way = jnp.select([phase == 0, phase == 1, phase == 2, phase == 3, phase == 4],
                     [above, down, tcp, lift, over], tcp)
    # track the object laterally while descending (it may have been nudged)
    vmax = es["speed"] * jnp.select([phase == 0, phase == 1, phase == 3, phase == 4], [0.3, 0.12, 0.2, 0.25], 0.1)
    pos = tcp + sim_env.clip_norm(way - tcp, vmax * env.control_dt)
    q_des = jnp.where(phase <= 1, sim_env.yaw_down_quat(gyaw), q_cur)
    rv = sim_env.clip_norm(sim_env.quat_to_rotvec(sim_env.quat_mul(sim_env.quat_conj(q_cur), q_des)),
                           2.0 * env.control_dt)
    quat = sim_env.quat_mul(q_cur, sim_env.rotvec_to_quat(rv))
    g = jnp.where((phase <= 1) | (phase >= 5), 1.0, 0.0)
    reached = jnp.linalg.norm(way - pos) < 0.004
    aligned = jnp.linalg.norm(rv) < 0.03
    adv = jnp.select([phase == 0, phase == 1, phase == 2, phase == 3, phase == 4, phase == 5],
                     [reached & aligned, reached & aligned, timer >= es["wait"], reached, reached,
                      timer >= es["wait"]], False)
    nxt = jnp.where(adv, jnp.minimum(phase + 1, 6), phase)
    es = dict(es, phase=nxt, timer=jnp.where(adv, 0, timer + 1))
    return jnp.concatenate([pos, quat, g[None]]), es


FINGER_OPEN = sim_env.FINGER_RANGE


def make_task(**kwargs):
  return PickPlaceTask(**kwargs)
