"""push: push a soft 3x3 lattice "bag" into a square target zone on the table.

The soft body (MJX has no flex): 9 sphere particles (3 slide joints each) joined by spatial-tendon
springs (structural + shear), self-collision off. Success: the particles' mean xy lies inside the
target zone shrunk by `SUCCESS_MARGIN` (|dx|, |dy| < 0.04 m). The scripted expert (closed loop,
privileged object state) lowers its closed fingers behind the bag, pushes it towards the zone centre
correcting laterally every step, approaches again from above if it slipped around the bag, stops
near the centre and lifts.

MJX evaluates every candidate contact pair every substep (sim/scenes/push.xml lists them);
`drop_palm_contacts` removes the palm's 9 for an A/B of what they cost (bench.py's
`sim --no-palm-contacts`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from wmdagger_jax.sim import env as sim_env
from wmdagger_jax.sim.tasks.base import Task

N, SPACING, RADIUS = 3, 0.03, 0.017
ZONE_HALF = 0.05
SUCCESS_MARGIN = 0.01
PUSH_Z = 0.014          # TCP height while pushing (finger bottoms ~1 cm above the table top)
STOP_TOL = 0.02         # expert stops pushing within this distance of the zone centre


def draw_layout(rng) -> dict:
  """What one episode's randomisation draws from its task key (PushTask.randomize): the bag's centre
  xy [2], the goal's direction (rad, within 45 degrees of +x) and distance (m) from it, the goal xy [2],
  the bag's yaw, and the key the hand's start is drawn from. Pure, so that the layouts of a run's
  episodes can be recomputed without the simulator (bench/goal_coverage.py)."""
  k1, k2, k3, k4, k5 = jax.random.split(rng, 5)
  c = jax.random.uniform(k1, (2,), minval=jnp.array([-0.13, -0.09]), maxval=jnp.array([-0.03, 0.09]))
  ang = jax.random.uniform(k2, (), minval=-np.pi / 4, maxval=np.pi / 4)
  dist = jax.random.uniform(k3, (), minval=0.12, maxval=0.2)
  return {"centre": c, "angle": ang, "distance": dist, "goal": c + dist * jnp.stack([jnp.cos(ang), jnp.sin(ang)]),
          "yaw": jax.random.uniform(k4, (), minval=-np.pi, maxval=np.pi), "hand_key": k5}


def lattice_xml(stiffness=60.0, damping=0.6) -> tuple[str, str]:
  """(bodies, tendons) MJCF snippets of the N x N particle lattice centred at the origin."""
  bodies, tendons = [], []
  offs = (np.arange(N) - (N - 1) / 2) * SPACING
  for i in range(N):
    for j in range(N):
      n = f"p{i}{j}"
      bodies.append(
          f'<body name="{n}" pos="{offs[i]:.4f} {offs[j]:.4f} {RADIUS + 0.0005:.4f}">'
          f'<joint name="{n}x" class="particle" axis="1 0 0"/><joint name="{n}y" class="particle" axis="0 1 0"/>'
          f'<joint name="{n}z" class="particle" axis="0 0 1"/>'
          f'<geom name="{n}" class="particle"/><site name="{n}" size="0.002"/></body>')
  pairs = []
  for i in range(N):
    for j in range(N):
      for di, dj in ((1, 0), (0, 1), (1, 1), (1, -1)):
        a, b = i + di, j + dj
        if 0 <= a < N and 0 <= b < N:
          pairs.append((f"p{i}{j}", f"p{a}{b}"))
  for a, b in pairs:
    tendons.append(f'<spatial stiffness="{stiffness}" damping="{damping}" width="0.001">'
                   f'<site site="{a}"/><site site="{b}"/></spatial>')
  return "\n    ".join(bodies), "<tendon>\n    " + "\n    ".join(tendons) + "\n  </tendon>"


class PushTask(Task):
  name = "push"
  play_box = ((-0.2, -0.18, 0.012), (0.2, 0.18, 0.12))  # metres, TCP waypoints of play data

  def xml(self) -> str:
    bodies, tendons = lattice_xml()
    s = super().xml()
    return s.replace("<!-- PARTICLES -->", bodies).replace("<!-- TENDONS -->", tendons)

  def setup(self, env):
    mj = env.mj_model
    names = [f"p{i}{j}" for i in range(N) for j in range(N)]
    self.particle_bodies = np.array([mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_BODY, n) for n in names])
    self.particle_qadr = np.array([[mj.jnt_qposadr[mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_JOINT, n + a)]
                                    for a in "xyz"] for n in names])  # [9, 3]
    self.rest = np.asarray(mj.body_pos[self.particle_bodies], np.float32)  # [9, 3]
    self.target_mocap = self.mocap_id(env, "target")

  # ---------------------------------------------------------------- state
  def particles(self, env, d):
    """Particle centres f32 [9, 3] (world)."""
    return d.xpos[self.particle_bodies]

  def randomize(self, env, rng, d):
    lay = draw_layout(rng)
    goal = lay["goal"]
    d = self.place(env, d, lay["centre"], lay["yaw"])
    d = d.replace(mocap_pos=d.mocap_pos.at[self.target_mocap].set(jnp.concatenate([goal, jnp.zeros(1)])))
    d = self.place_hand(env, d, lay["hand_key"], jax.random.fold_in(lay["hand_key"], 1), 0.0)
    return d, {"goal": goal}

  def place(self, env, d, centre, yaw):
    """Puts the lattice (rest shape, rotated by yaw) with its centre at xy `centre`, at rest."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    R = jnp.array([[c, -s], [s, c]])
    xy = jnp.asarray(self.rest[:, :2]) @ R.T + centre
    off = xy - jnp.asarray(self.rest[:, :2])
    qpos = d.qpos.at[self.particle_qadr[:, 0]].set(off[:, 0]).at[self.particle_qadr[:, 1]].set(off[:, 1])
    qpos = qpos.at[self.particle_qadr[:, 2]].set(0.0)
    return d.replace(qpos=qpos, qvel=jnp.zeros_like(d.qvel))

  def object_xy(self, env, d):
    return jnp.mean(self.particles(env, d)[:, :2], axis=0)

  def object_pos(self, env, d):
    """f32 [3]: the bag's centre (mean particle position)."""
    return jnp.mean(self.particles(env, d), axis=0)

  def success(self, env, d, info):
    err = jnp.abs(self.object_xy(env, d) - info["goal"])
    return jnp.all(err < ZONE_HALF - SUCCESS_MARGIN)

  def perturb(self, env, rng, d, info, scale):
    """Shifts the bag by `scale` metres in a random direction (same goal)."""
    a = jax.random.uniform(rng, (), minval=-np.pi, maxval=np.pi)
    qpos = d.qpos
    qpos = qpos.at[self.particle_qadr[:, 0]].add(scale * jnp.cos(a))
    qpos = qpos.at[self.particle_qadr[:, 1]].add(scale * jnp.sin(a))
    return d.replace(qpos=qpos)

  # ---------------------------------------------------------------- scripted expert
  def expert_init(self, env, rng, state, noise):
    """noise: {"waypoint": metres, "timing": relative}. Returns the per-episode expert state."""
    k = jax.random.split(rng, 4)
    return {
        "phase": jnp.zeros((), jnp.int32),
        "pre_noise": noise["waypoint"] * jax.random.normal(k[0], (3,)),
        "aim_noise": 0.5 * noise["waypoint"] * jax.random.normal(k[1], ()),
        "speed": 1.0 + noise["timing"] * jax.random.uniform(k[2], (), minval=-1.0, maxval=1.0),
        "stop_tol": STOP_TOL * jax.random.uniform(k[3], (), minval=0.6, maxval=1.0),
    }

  def _expert_geometry(self, env, state, es):
    """What every expert decision reads: the commanded TCP and the push line through the bag."""
    d = state.data
    cmd = env.commanded_pose(d)  # increments from the last command: no drift from the weld's lag
    c = self.object_xy(env, d)
    to_goal = state.info["task"]["goal"] - c
    gdist = jnp.linalg.norm(to_goal)
    u = to_goal / jnp.maximum(gdist, 1e-6)
    lat = jnp.array([-u[1], u[0]])
    behind = c - u * (0.045 + RADIUS + 0.012) + lat * es["aim_noise"]
    pre = jnp.concatenate([behind - 0.01 * u, jnp.array([0.05])]) + es["pre_noise"] * jnp.array([1, 1, 0.3])
    rel = cmd[:2] - c
    # slipped around the bag (no longer behind it, or off its side)
    lost = (jnp.dot(rel, u) > -0.035) | (jnp.abs(jnp.dot(rel, lat)) > 0.035)
    return dict(tcp=cmd[:3], q_cur=cmd[3:], c=c, gdist=gdist, u=u, lat=lat, pre=pre, lost=lost)

  def expert_phase(self, env, state, es):
    """The phase the expert's state machine should be in at this state, read from the state alone.

    DAgger's labeller (baselines/dagger.py) uses it: under the policy's actions the history-tracked
    phase of `expert_act` would never advance past the approach unless the policy happens to pass
    within 6 mm of the expert's own pre-push waypoint, and every later state would be labelled "go
    back up to the approach point". Here: done (3) once the bag is within stop_tol of the goal;
    pushing (2) when the TCP is at pushing height behind the bag; descending (1) above the
    pre-push point; else approaching (0)."""
    g = self._expert_geometry(env, state, es)
    low = g["tcp"][2] < PUSH_Z + 0.012
    above_pre = jnp.linalg.norm(g["tcp"][:2] - g["pre"][:2]) < 0.012
    return jnp.select([g["gdist"] < es["stop_tol"], low & ~g["lost"], above_pre], [3, 2, 1], 0).astype(jnp.int32)

  def expert_act(self, env, state, es):
    g = self._expert_geometry(env, state, es)
    tcp, q_cur, c, gdist, u, lat, pre = (g[k] for k in ("tcp", "q_cur", "c", "gdist", "u", "lat", "pre"))
    yaw = jnp.arctan2(u[1], u[0])
    phase = es["phase"]
    low = jnp.concatenate([pre[:2], jnp.array([PUSH_Z])])
    push = jnp.concatenate([c + jnp.minimum(0.03, gdist) * u + lat * es["aim_noise"], jnp.array([PUSH_Z])])
    up = jnp.concatenate([tcp[:2], jnp.array([0.1])])
    way = jnp.select([phase == 0, phase == 1, phase == 2], [pre, low, push], up)
    slow = jnp.clip(gdist / 0.06, 0.35, 1.0)  # slow down near the goal: the bag slides on
    vmax = es["speed"] * jnp.select([phase == 0, phase == 1, phase == 2], [0.35, 0.15, 0.12 * slow], 0.15)
    pos = tcp + sim_env.clip_norm(way - tcp, vmax * env.control_dt)
    q_des = jnp.where(phase >= 3, q_cur, sim_env.yaw_down_quat(yaw))
    rv = sim_env.clip_norm(sim_env.quat_to_rotvec(sim_env.quat_mul(sim_env.quat_conj(q_cur), q_des)),
                           2.0 * env.control_dt)
    quat = sim_env.quat_mul(q_cur, sim_env.rotvec_to_quat(rv))
    reached = jnp.linalg.norm(way - tcp) < 0.006
    aligned = jnp.linalg.norm(rv) < 0.05
    nxt = jnp.where((phase <= 1) & reached & aligned, phase + 1, phase)
    nxt = jnp.where((phase == 2) & (gdist < es["stop_tol"]), 3, nxt)
    # slipped around the bag: lift and approach again
    nxt = jnp.where((phase == 2) & (nxt == 2) & g["lost"], 0, nxt)
    action = jnp.concatenate([pos, quat, jnp.zeros(1)])
    return action, dict(es, phase=nxt)


def drop_palm_contacts(env) -> None:
  """Removes the palm's collision bits in `env` (a push Env) and rebuilds its MJX model and initial
  data: 27 candidate contacts instead of 36 (116 constraint rows instead of 152), a 1.33x cheaper
  control step on 2 CPU cores at 64 envs. Not the default, because it is not the same physics to the
  bit: the constraint arrays' sizes change XLA's rounding, and the contact-rich pushing amplifies it
  (over 64 full expert episodes 15 drifted apart by mm to cm from step 24, with the same 64 successes,
  while the palm never came within 2.7 cm of a particle); and a hand tilted more than about 28 degrees
  at the lowest TCP height would pass the palm through the bag. For bench.py's `sim
  --no-palm-contacts` and tests/sim/test_push_contacts.py."""
  palm = mujoco.mj_name2id(env.mj_model, mujoco.mjtObj.mjOBJ_GEOM, "palm")
  env.mj_model.geom_contype[palm], env.mj_model.geom_conaffinity[palm] = 0, 0
  env.model = sim_env.mjx.put_model(env.mj_model)
  env._data0 = sim_env.mjx.make_data(env.model)


def make_task(**kwargs):
  return PushTask(**kwargs)
