"""Push: how many control steps the scripted expert needs from each evaluation episode's initial state,
beside the methods' closed-loop outcome there (issue 15's analysis of the oracle world model's ceiling:
every failure at the far-left goals runs to the step limit).

  python bench/expert_steps.py RESULTS.json [RESULTS2.json ...] [--label a,b] [--config push:gpu]
      [--seed 12345] [--noise demo|none] [--limit N] [--render-per-bin N] [--fovy-deg DEG]

The expert (sim/expert.expert_controller, the collect stage's noise with --noise demo, none with
--noise none) starts from env.reset(fold_in(PRNGKey(eval.seed), i)), the evaluation's initial state of
episode i (sim/evaluate.episode_keys), and runs `--limit` control steps (default: twice
sim.max_episode_steps, so that a goal the expert reaches late is told from one it never reaches). No
frame is rendered. Prints one JSON object: per 15-degree bin of the goal's direction
(bench/goal_coverage.push_draws), the episodes, the expert's success within the evaluation's limit and
within --limit, the median steps it took; and per method its successes, its median steps when it
succeeded, and how many of its failures start from a state the expert needed more than 0.8 x the
limit for. On 2 CPU cores the gpu config's 256 episodes take about 3 minutes (8 envs a batch).
--render-per-bin N also renders the expert's frames in the first N episodes of each bin and adds the
share of its steps (up to its success) in which the target zone, and the bag, are not visible: out of
the frame or hidden, the zone mostly behind the bag (`visibility_along_path`): whether an image-only
policy can see where to push. --fovy-deg renders with another field of view (the camera only: the
expert does not look).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

import jax
import numpy as np

from wmdagger_jax import configs
from wmdagger_jax.aggregation import objects
from wmdagger_jax.sim import collect
from wmdagger_jax.sim import env as sim_env
from wmdagger_jax.sim import evaluate, expert
from wmdagger_jax.sim import rollout as sim_rollout

SLOW_FRACTION = 0.8  # an episode the expert needs more than this share of the limit for is "slow"


def expert_rollouts(config, keys, num_steps: int, noise: dict, render: bool = False) -> dict:
  """{"steps" int [N]: the first control step after which the episode from env.reset(keys[i]) counts
  as solved under the scripted expert (1-based: the number of steps taken), or -1 within num_steps;
  with render, "image" uint8 [N, num_steps, H, W, 3]: the frame each action was chosen from}."""
  env = sim_env.make_env(config.sim, render=render)
  init, act = expert.expert_controller(env, noise)

  def one(key):
    s = env.reset(key)

    def record_act(s, c, _chunk, _j, _t):
      a, c = act(s, c)
      return a, c, ({"image": s.obs["image"]} if render else {})

    def after(s, new, c, t):
      return new, c, {"success": new.info["success"]}

    _, _, rec = sim_rollout.closed_loop(env.step, s, init(jax.random.fold_in(key, 1), s), act=record_act,
                                        after=after, num_plans=1, steps_per_plan=num_steps)
    return jax.tree.map(lambda x: x[0], rec)

  fn = jax.jit(jax.vmap(one))
  batch = expert.safe_batch(len(keys))
  calls = [0]

  def call(k, _):  # expert.run_keys' batches (the last padded), with a line of progress each
    out = jax.block_until_ready(fn(k))
    calls[0] += 1
    print(f"  expert{' (rendering)' if render else ''}: batch {calls[0]} / {-(-len(keys) // batch)}",
          file=sys.stderr, flush=True)
    return out

  rec = expert.run_keys(call, keys, batch)
  first = expert.first_success(rec.pop("success"))
  return {"steps": np.where(first >= 0, first + 1, -1), **rec}


def visibility_along_path(images, steps, classes) -> dict[str, np.ndarray]:
  """Per episode [N], over the frames up to its success (all of them when it never succeeds): the
  share of frames in which the target zone is not visible (under goal_visibility's 0.2 % of the
  image: out of the frame or hidden behind another object) and in which the bag is not, labelled by colour (aggregation/objects.label_map)."""
  from goal_visibility import BAG, ZONE, ZONE_EDGES  # noqa: PLC0415  (bench/, beside this file)
  labels = objects.label_map(images, classes)  # [N, T, H, W]
  zone, bag = (labels == ZONE).mean((2, 3)), (labels == BAG).mean((2, 3))
  T = images.shape[1]
  upto = np.arange(T)[None] < np.where(np.asarray(steps) > 0, steps, T)[:, None]  # [N, T]
  out = {}
  for name, share in (("zone", zone), ("bag", bag)):
    gone = (share < ZONE_EDGES[1]) & upto
    out[f"{name}_not_visible"] = gone.sum(1) / upto.sum(1)
  return out


def steps_table(expert_steps, limit: int, angle_deg, flags: dict, lengths: dict, bins) -> dict:
  """The JSON table of the module docstring: expert_steps int [N] (-1: never), the evaluation's step
  limit, each episode's goal angle, each method's success flags and episode lengths [N]."""
  e = np.asarray(expert_steps)
  solved = e > 0
  which = np.digitize(np.asarray(angle_deg, np.float64), np.asarray(bins)[1:-1])
  slow = ~solved | (e > SLOW_FRACTION * limit)

  def med(x):
    return float(np.median(x)) if len(x) else None

  rows = []
  for b in range(len(bins) - 1):
    sel = which == b
    row = {"bin_deg": f"{bins[b]}..{bins[b + 1]}", "episodes": int(sel.sum()),
           "expert_within_limit": int((solved & (e <= limit) & sel).sum()),
           "expert_at_all": int((solved & sel).sum()),
           "expert_median_steps": med(e[sel & solved]),
           "expert_max_steps": int(e[sel & solved].max()) if (sel & solved).any() else None,
           "expert_slow": int((slow & sel).sum()), "methods": {}}
    for m, f in flags.items():
      f = np.asarray(f, bool)
      row["methods"][m] = {"successes": int((f & sel).sum()),
                           "median_steps_when_solved": med(np.asarray(lengths[m])[f & sel]),
                           "failures_from_slow_states": int((~f & sel & slow).sum()),
                           "failures": int((~f & sel).sum())}
    rows.append(row)
  return {"limit": limit, "slow_fraction": SLOW_FRACTION, "bins": rows}


def main(argv=None) -> dict:
  ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument("results", nargs="+", help="evaluate stages' results.json (one eval seed and episode count)")
  ap.add_argument("--label", default="")
  ap.add_argument("--config", default="push:gpu", help="the runs' config (its sim section)")
  ap.add_argument("--seed", type=int, default=12345, help="the runs' eval.seed")
  ap.add_argument("--noise", choices=("demo", "none"), default="demo",
                  help="the expert's waypoint and timing noise: the collect stage's, or none")
  ap.add_argument("--limit", type=int, default=0, help="steps the expert runs (0: twice sim.max_episode_steps)")
  ap.add_argument("--fovy-deg", type=float, default=0.0,
                  help="the camera's vertical field of view instead of the config's sim.fovy_deg (0: the config's)")
  ap.add_argument("--render-per-bin", type=int, default=0,
                  help="render the expert's path of this many episodes a bin (the first of each) and report the "
                       "share of its steps with the target zone / the bag not visible (0: none)")
  a = ap.parse_args(argv)
  import goal_coverage  # noqa: PLC0415  (bench/, beside this file: the push draws)
  import paired  # noqa: PLC0415  (bench/paired.py: the same loading and its checks)
  labels = [x for x in a.label.split(",") if x] or None
  flags = paired.load_runs(a.results, labels)  # {"label:method": flags}, its checks of seed and count
  lengths = paired.load_runs(a.results, labels, field="length", dtype=np.int64)
  n = len(next(iter(flags.values())))
  c = configs.load(a.config)
  if c.sim.task != "push":
    raise SystemExit(f"--config {a.config}: sim.task={c.sim.task!r}; this analysis bins push's goal directions")
  limit = int(c.sim.max_episode_steps)
  if a.fovy_deg:
    c.sim.fovy_deg = float(a.fovy_deg)
  keys = evaluate.episode_keys(a.seed, n)
  noise = collect.expert_noise(c) if a.noise == "demo" else {"waypoint": 0.0, "timing": 0.0}
  steps = expert_rollouts(c, keys, a.limit or 2 * limit, noise)["steps"]
  angle = np.degrees(goal_coverage.push_draws(keys)["angle"])
  out = {"config": a.config, "fovy_deg": float(c.sim.fovy_deg), "noise": noise, **steps_table(steps, limit, angle, flags, lengths, goal_coverage.ANGLE_BINS)}
  if a.render_per_bin:
    bins = goal_coverage.ANGLE_BINS
    which = np.digitize(angle, bins[1:-1])
    rows = np.concatenate([np.flatnonzero(which == b)[:a.render_per_bin] for b in range(len(bins) - 1)])
    seen = expert_rollouts(c, keys[rows], limit, noise, render=True)
    vis = visibility_along_path(seen["image"], seen["steps"], objects.task_colour_classes(c.sim.task))
    for b, row in enumerate(out["bins"]):
      sel = which[rows] == b
      row["rendered_episodes"] = int(sel.sum())
      for name, share in vis.items():
        row[f"expert_{name}_share_of_steps"] = round(float(share[sel].mean()), 3) if sel.any() else None
  print(json.dumps(out, indent=1))
  return out


if __name__ == "__main__":
  sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
  main()
