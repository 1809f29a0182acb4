"""Where one MJX physics substep of a task's scene goes: each part of `mjx.step` (kinematics and the
mass matrix, collision, building the constraints, velocity / actuation / acceleration terms, the
constraint solve, the implicit integration) jitted and vmapped on its own over `--envs` envs in a
state 40 expert steps into an episode, warm median of 5 calls, beside one fused `mjx.step`, the
expert's action and a control step (`env.step`: all its substeps). Prints the device and one JSON line.

  python bench/sim_profile.py [--task push] [--envs 64] [--no-palm-contacts]

It calls MJX's internal stage functions (mujoco.mjx._src; written against mujoco-mjx 3.17.0), so a
later MJX may rename them. The parts' sum exceeds the fused step (each part's own launch and copies).
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import numpy as np
from mujoco.mjx._src import collision_driver, constraint, forward, smooth, solver

from wmdagger_jax.sim import env as sim_env
from wmdagger_jax.sim import expert, tasks
from wmdagger_jax.sim.mujoco_import import mjx

NOISE = {"waypoint": 0.01, "timing": 0.15}


def median_seconds(fn, *args, calls: int = 5) -> float:
  fn = jax.jit(fn)
  jax.block_until_ready(fn(*args))
  times = []
  for _ in range(calls):
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    times.append(time.perf_counter() - t0)
  return float(np.median(times))


def profile(task: str, envs: int, palm_contacts: bool = True) -> dict:
  env = sim_env.Env(tasks.get_task(task), render=False, max_episode_steps=10 ** 6)
  if not palm_contacts:
    from wmdagger_jax.sim.tasks import push  # lazy: push only
    push.drop_palm_contacts(env)
  m = env.model
  init, act = expert.expert_controller(env, NOISE)

  @jax.jit
  def warm(keys):  # 40 expert steps: the hand at the bag, contacts in play
    s = jax.vmap(env.reset)(keys)
    c = jax.vmap(init)(keys, s)

    def body(carry, _):
      s, c = carry
      a, c = jax.vmap(act)(s, c)
      return (jax.vmap(env.step)(s, a), c), None

    (s, c), _ = jax.lax.scan(body, (s, c), None, length=40)
    return s, c

  s, c = warm(jax.random.split(jax.random.PRNGKey(0), envs))
  d = s.data

  def positions(m, d):
    for f in (smooth.kinematics, smooth.com_pos, smooth.camlight, smooth.tendon, smooth.crb,
              smooth.tendon_armature, smooth.factor_m):
      d = f(m, d)
    return d

  def velocities(m, d):
    d = smooth.transmission(m, d)
    d = forward.fwd_velocity(m, d)
    d = forward.fwd_actuation(m, d)
    return forward.fwd_acceleration(m, d)

  parts = (("positions (kinematics, tendons, mass matrix, factorisation)", positions),
           ("collision", collision_driver.collision), ("make_constraint", constraint.make_constraint),
           ("velocity, actuation, acceleration", velocities), ("solve", solver.solve),
           ("implicit integration", forward.implicit))
  ms = {}
  for name, fn in parts:  # each part timed on the state the parts before it made
    vfn = jax.vmap(lambda d, fn=fn: fn(m, d))
    ms[name] = 1e3 * median_seconds(vfn, d)
    d = jax.jit(vfn)(d)
  total = sum(ms.values())
  a, _ = jax.vmap(act)(s, c)
  return {"task": task, "envs": envs, "palm_contacts": palm_contacts,
          "contacts": int(env._data0._impl.ncon), "constraint_rows": int(env._data0._impl.efc_J.shape[0]),
          "touching_contacts_per_env": float((s.data._impl.contact.dist < 0).sum(-1).mean()),
          "part_ms": {k: round(v, 3) for k, v in ms.items()},
          "part_share": {k: round(v / total, 3) for k, v in ms.items()},
          "fused_substep_ms": round(1e3 * median_seconds(jax.vmap(lambda d: mjx.step(m, d)), s.data), 3),
          "expert_act_ms": round(1e3 * median_seconds(lambda s, c: jax.vmap(act)(s, c), s, c), 3),
          "control_step_ms": round(1e3 * median_seconds(lambda s, a: jax.vmap(env.step)(s, a), s, a), 3)}


def main(argv=None) -> None:
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--task", default="push")
  ap.add_argument("--envs", type=int, default=64)
  ap.add_argument("--no-palm-contacts", action="store_true", help="push: without the palm's particle pairs")
  a = ap.parse_args(argv)
  dev = jax.devices()[0]
  print(f"device: {dev.platform} {getattr(dev, 'device_kind', '')}, jax {jax.__version__}", flush=True)
  print(json.dumps(profile(a.task, a.envs, not a.no_palm_contacts)), flush=True)


if __name__ == "__main__":
  main()
