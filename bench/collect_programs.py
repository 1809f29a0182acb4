"""The collect stage's rollouts: one program for the demos and the play data (sim/collect.py's
`program`, a per-env flag picking the controller) against one program each (the expert's and the play
controller's own `expert.rollout_fn`, what collect compiled before), in one process, each variant
timed from its first call (compile included) to its last episode, and the episodes compared.

  python bench/collect_programs.py --config push:tiny [--order one,two] [--demos 3 --play-steps 1000]

Prints the device, each variant's seconds and their ratio, and the largest difference between the
two variants' episodes (0.0 where the batch widths agree, as on CPU: 8 envs either way).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from wmdagger_jax import parallel  # noqa: E402  (after the path: the clone's package)

parallel.configure_xla()  # this entry point's one side effect, before JAX starts

import jax  # noqa: E402
import numpy as np  # noqa: E402

from wmdagger_jax import configs  # noqa: E402
from wmdagger_jax.data import episodes as wm_episodes  # noqa: E402
from wmdagger_jax.sim import collect, expert  # noqa: E402
from wmdagger_jax.sim import env as sim_env  # noqa: E402
from wmdagger_jax.sim import play as sim_play  # noqa: E402


def two_programs(env, c, rng):
  """Demos and play as collect made them with a program each (sim.num_envs-sized expert batches until
  enough succeeded; play in batches of min(episodes, sim.num_envs, 256))."""
  B = expert.safe_batch(min(c.sim.num_envs, 256))
  fe = expert.rollout_fn(env, lambda _: expert.expert_controller(env, collect.expert_noise(c)), env.max_episode_steps)
  demos, b = [], 0
  while len(demos) < c.data.num_demos:
    traj = expert.run_batches(fe, jax.random.fold_in(jax.random.fold_in(rng, 0), b), B, B)
    demos += [e for e in expert.to_episodes(env, traj, source="expert", meta={"batch": b}) if wm_episodes.is_finite(e)]
    b += 1
  n = -(-c.data.play_steps // c.data.play_episode_steps)
  fp = expert.rollout_fn(env, lambda _: sim_play.play_controller(env, p_hold_orientation=c.data.play_hold_orientation),
                         c.data.play_episode_steps)
  traj = expert.run_batches(fp, jax.random.fold_in(rng, 1), n, expert.safe_batch(min(n, c.sim.num_envs, 256)))
  return demos[:c.data.num_demos], expert.to_episodes(env, traj, source="play", only_success=False)


def one_program(env, c, rng):
  prog = collect.program(env, c)
  demos, _ = collect.collect_demos(env, c, jax.random.fold_in(rng, 0), prog=prog)
  play, _ = collect.collect_play(env, c, jax.random.fold_in(rng, 1), prog=prog)
  return demos, play


def main(argv=None):
  p = argparse.ArgumentParser()
  p.add_argument("--config", default="push:tiny")
  p.add_argument("--order", default="one,two", help="which variant runs first")
  p.add_argument("--demos", type=int, default=3)
  p.add_argument("--play-steps", type=int, default=1000)
  a = p.parse_args(argv)
  c = configs.load(a.config)
  c.data.num_demos, c.data.play_steps = a.demos, a.play_steps
  d = jax.devices()[0]
  print(f"device: {d.platform} {d.device_kind} x {jax.device_count()} jax {jax.__version__}")
  env = sim_env.make_env(c.sim, render=True)
  rng = jax.random.fold_in(jax.random.PRNGKey(c.seed), 7)
  fns, out, secs = {"one": one_program, "two": two_programs}, {}, {}
  for name in a.order.split(","):
    t = time.perf_counter()
    out[name] = fns[name](env, c, rng)
    secs[name] = time.perf_counter() - t
    print(f"{name} program(s): {secs[name]:.1f} s ({len(out[name][0])} demos, {len(out[name][1])} play episodes)",
          flush=True)
  worst = 0.0
  for x, y in zip(out["one"][0] + out["one"][1], out["two"][0] + out["two"][1]):
    for k in ("image", "pose", "gripper", "action"):
      worst = max(worst, float(np.abs(x[k].astype(np.float64) - y[k]).max()))
    for k in y["sim_state"]:
      worst = max(worst, float(np.abs(x["sim_state"][k].astype(np.float64) - y["sim_state"][k]).max()))
  print(f"one / two = {secs['one'] / secs['two']:.2f}; largest episode difference {worst}")


if __name__ == "__main__":
  main()
