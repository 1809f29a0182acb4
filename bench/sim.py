"""Throughput of the MJX envs with the eye-in-hand JAX renderer: env-steps/s for N envs.

  python bench/sim.py --task push --envs 1024 4096 --image 64 --steps 50
  python bench/sim.py --task push --envs 64 --steps 20 --no-render      # physics only

One jitted program per (envs, render): reset, then a `lax.scan` of `--steps` control steps (each
`sim.substeps` physics substeps + one rendered frame; sim/rollout.py's closed loop) driven by the
task's scripted expert; timed
after one warm-up call. Prints one JSON line per setting. Needs only jax + mujoco/mjx (no tfds,
no ml_collections). On CPU keep --envs <= 256 (docs/simulation.md: larger batches deadlocked on jax 0.10.2).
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
from wmdagger_jax.sim import expert, rollout, tasks  # noqa: E402


def bench(task: str, num_envs: int, steps: int, image: int, render: bool, substeps: int) -> dict:
  env = sim_env.Env(tasks.get_task(task), image_size=(image, image), render=render, substeps=substeps,
                    max_episode_steps=10 ** 6)
  init, act = expert.expert_controller(env, {"waypoint": 0.01, "timing": 0.1})

  def run(keys):  # the sim's one closed loop (sim/rollout.py) of the batch, one plan of `steps` steps
    s = jax.vmap(env.reset)(keys)

    def expert_act(s, c, _chunk, _j, _t):
      a, c = jax.vmap(act)(s, c)
      return a, c, {}

    s, c, _ = rollout.closed_loop(jax.vmap(env.step), s, jax.vmap(init)(keys, s), act=expert_act, num_plans=1,
                                  steps_per_plan=steps)
    img = s.obs["image"].astype(jnp.float32).mean() if render else 0.0
    return s.obs["pose"].sum() + img

  fn = jax.jit(run)
  keys = jax.random.split(jax.random.PRNGKey(0), num_envs)
  t0 = time.time()
  jax.block_until_ready(fn(keys))
  compile_s = time.time() - t0
  t0 = time.time()
  jax.block_until_ready(fn(jax.random.split(jax.random.PRNGKey(1), num_envs)))
  dt = time.time() - t0
  return {"task": task, "envs": num_envs, "steps": steps, "image": image if render else 0,
          "substeps": substeps, "env_steps_per_s": num_envs * steps / dt,
          "seconds": dt, "first_call_s": compile_s, "device": str(jax.devices()[0])}


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--task", default="push")
  p.add_argument("--envs", type=int, nargs="+", default=[64])
  p.add_argument("--steps", type=int, default=50)
  p.add_argument("--image", type=int, default=64)
  p.add_argument("--substeps", type=int, default=10)
  p.add_argument("--no-render", action="store_true")
  a = p.parse_args(argv)
  for n in a.envs:
    print(json.dumps(bench(a.task, n, a.steps, a.image, not a.no_render, a.substeps)), flush=True)


if __name__ == "__main__":
  main()
