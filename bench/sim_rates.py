"""Measures, per task, the scripted expert's success over N random initial states and "the problem
is real": open-loop replay of each successful demo's actions from the same initial state with the
object moved by --shift metres, against the closed-loop expert from those very states.

  python bench/sim_rates.py --task push --n 100 --shift 0.03
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from wmdagger_jax import parallel  # noqa: E402  (after the path: the clone's package)

parallel.configure_xla()  # this entry point's one side effect, before JAX starts

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from wmdagger_jax.sim import env as sim_env  # noqa: E402
from wmdagger_jax.sim import expert, tasks  # noqa: E402

STEPS = {"push": 80, "pick_place": 100, "insert": 130, "fold": 130}


def main(argv=None):
  p = argparse.ArgumentParser()
  p.add_argument("--task", default="push")
  p.add_argument("--n", type=int, default=100)
  p.add_argument("--shift", type=float, default=0.03)
  p.add_argument("--image", type=int, default=32)
  p.add_argument("--batch", type=int, default=0, help="envs per call (default: sim.expert.safe_batch)")
  a = p.parse_args(argv)
  T = STEPS[a.task]
  B = a.batch or expert.safe_batch(a.n)
  env = sim_env.Env(tasks.get_task(a.task), image_size=(a.image, a.image), max_episode_steps=T)
  noise = {"waypoint": 0.01, "timing": 0.15}
  rng = jax.random.PRNGKey(123)
  t0 = time.time()
  fe = expert.rollout_fn(env, lambda _: expert.expert_controller(env, noise), T)
  traj = expert.run_batches(fe, rng, a.n, B)
  ok = traj["success"][:, -1]
  t1 = time.time()
  fr = expert.rollout_fn(env, expert.replay_controller, T, perturb=a.shift)
  rep = expert.run_batches(fr, rng, a.n, B, arg=jnp.asarray(traj["action"]))["success"][:, -1]
  t2 = time.time()
  fp = expert.rollout_fn(env, lambda _: expert.expert_controller(env, noise), T, perturb=a.shift)
  closed = expert.run_batches(fp, rng, a.n, B)["success"][:, -1]
  t3 = time.time()
  print(json.dumps({"task": a.task, "n": a.n, "steps": T, "expert_success": float(ok.mean()),
                    "shift_m": a.shift, "open_loop_success": float(rep[ok].mean()),
                    "open_loop_failure": float(1 - rep[ok].mean()),
                    "closed_loop_expert_success_shifted": float(closed.mean()),
                    "mean_success_step": float(expert.first_success(traj["success"])[ok].mean()),
                    "seconds": [round(t1 - t0, 1), round(t2 - t1, 1), round(t3 - t2, 1)]}), flush=True)


if __name__ == "__main__":
  main()
