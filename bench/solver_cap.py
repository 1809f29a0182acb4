"""Whether a lower line-search cap (`ls_iterations`) leaves a scene's episodes the same to the bit, and
what it saves: for each cap, the scripted expert's and the play controller's episodes from the same keys
(no render: the render does not touch the physics), every step's qpos compared with the first cap's,
and the warm seconds of one batch of each (the best of 3 calls). Prints the device and one JSON line per cap.

  python bench/solver_cap.py [--task push] [--caps 8,6,4,3] [--envs 16] [--steps 120] [--batch 8]

On a CPU the envs run in batches of at most 8 (sim.expert.CPU_MAX_BATCH); the timing is the best of 3 warm calls
of one batch. Under vmap the line search runs every iteration of its cap whatever an env needs, so a cap
at or above the most any step uses changes nothing but the time.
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
import numpy as np  # noqa: E402

from wmdagger_jax.sim import env as sim_env  # noqa: E402
from wmdagger_jax.sim import expert, tasks  # noqa: E402
from wmdagger_jax.sim import play as sim_play  # noqa: E402

NOISE = {"waypoint": 0.01, "timing": 0.15}


def rollouts(task: str, cap: int, envs: int, steps: int, batch: int) -> dict:
  """{controller: (qpos [envs, steps, nq], warm seconds of one batch, best of 3)} for the expert and play."""
  env = sim_env.Env(tasks.get_task(task), render=False, max_episode_steps=10 ** 6, ls_iterations=cap)
  controllers = {"expert": lambda _: expert.expert_controller(env, NOISE),
                 "play": lambda _: sim_play.play_controller(env, p_object=0.6, p_hold_orientation=0.5)}
  out = {}
  for name, ctrl in controllers.items():
    fn = expert.rollout_fn(env, ctrl, steps)
    keys = expert.batch_keys(jax.random.PRNGKey(11 if name == "play" else 3), envs, batch)
    qpos = expert.run_keys(fn, keys, batch)["sim_state"]["qpos"]
    times = []
    for _ in range(3):
      t0 = time.perf_counter()
      jax.block_until_ready(fn(keys[:batch], None))
      times.append(time.perf_counter() - t0)
    out[name] = (qpos, min(times))
  return out


def main(argv=None) -> None:
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--task", default="push")
  ap.add_argument("--caps", default="8,6,4,3", help="comma-separated; the first is the reference")
  ap.add_argument("--envs", type=int, default=16)
  ap.add_argument("--steps", type=int, default=120)
  ap.add_argument("--batch", type=int, default=8)
  a = ap.parse_args(argv)
  caps = [int(c) for c in a.caps.split(",")]
  batch = expert.safe_batch(min(a.batch, a.envs))
  dev = jax.devices()[0]
  print(f"device: {dev.platform} {getattr(dev, 'device_kind', '')}, jax {jax.__version__}", flush=True)
  ref = None
  for cap in caps:
    res = rollouts(a.task, cap, a.envs, a.steps, batch)
    ref = ref or res
    row = {"task": a.task, "cap": cap, "envs": a.envs, "steps": a.steps, "batch": batch}
    for name, (qpos, sec) in res.items():
      diff = np.abs(qpos - ref[name][0]).reshape(a.envs, a.steps, -1).max(-1)
      first = [int(np.argmax(d > 0)) for d in diff if (d > 0).any()]
      row[name] = {"equal_episodes": a.envs - len(first), "first_diverging_steps": sorted(first),
                   "max_qpos_diff": float(diff.max()), "warm_batch_s": round(sec, 3),
                   "speedup_vs_first_cap": round(ref[name][1] / sec, 3)}
    print(json.dumps(row), flush=True)


if __name__ == "__main__":
  main()
