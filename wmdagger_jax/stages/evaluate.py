"""Stage `evaluate`: closed-loop success of every trained policy in the simulator.

Each method's policy (policy/<method>/, `training.policy.load_policy`) acts in `eval.num_episodes`
episodes of the task (pick_place's with the object set `config.eval_objects`: the paper's unseen
objects with eval.objects=unseen), stepped `eval.batch_size` at a time by the sim's vectorised harness
(`wmdagger_jax.sim.evaluate.evaluate`: the policy inside the jitted rollout, each chunk's first
`policy.execute_steps` actions executed, then re-planning). The initial states come from `eval.seed`
alone, so every method meets the same episodes. Success rates get Wilson 95% intervals.

Outputs (out_dir):
  results.json            {"num_episodes", "seed", "methods": {m: {"success": [bool], "length": [int]}}}
  methods/<m>.json        the same per method as soon as it is done (resume after an interrupt, also
                          with other eval.methods), with its reuse_key, under which alone it counts as
                          done: re-run with another eval.methods (run.overwrite=True), a method
                          evaluated before with the same policy and episodes is copied, not re-run
  videos/<m>_<i>.mp4|gif  the first `eval.num_videos` episodes of each method
"""

from __future__ import annotations

import json
import pathlib
import re
from typing import Callable

import numpy as np

from wmdagger_jax import config as wm_config
from wmdagger_jax import pipeline, rundir, stats, video, workdir
from wmdagger_jax.sim import env as sim_env
from wmdagger_jax.sim import evaluate as sim_evaluate
from wmdagger_jax.training import policy as policy_lib


def sim_harness(config, progress=None) -> Callable:
  """`harness(policy, *, num_episodes, seed, batch_size, num_videos) -> {"success" bool [N], "length"
  int [N], "videos" uint8 [V, T, H, W, 3] (optional)}` over the sim's evaluation harness.

  One env for every call, so the methods' policies (same architecture, other weights) share one
  compiled closed-loop rollout (`sim.evaluate` caches it per env and policy signature): one MJX
  compile for the whole stage instead of two per method. progress: an optional tqdm-like
  `progress(iterable, total=, desc=)` for a bar over each method's batches."""
  env = sim_env.make_env(config.sim, render=True, objects=wm_config.eval_objects(config))

  def harness(policy, *, num_episodes, seed, batch_size, num_videos):
    prog = None
    if progress is not None:
      name = getattr(policy, "meta", {}).get("method", "")
      prog = lambda it, **kw: progress(it, **{**kw, "desc": f"{name} {kw.get('desc', '')}".strip()})
    out = sim_evaluate.evaluate(policy, env, num_episodes=num_episodes, seed=seed, batch_size=batch_size,
                                execute_steps=policy.execute_steps, num_videos=num_videos, progress=prog)
    return {"success": np.asarray(out["success"], bool), "length": np.asarray(out["length"], np.int64),
            "videos": out.get("videos")}

  return harness


def evaluate_methods(config, policy_dir, out_dir, harness: Callable, *, methods=None, log=None,
                     progress=None, reuse_dir=None, reuse_key: Callable[[str], str] | None = None,
                     log_clip: Callable[[str, int, np.ndarray], None] | None = None) -> dict:
  """Runs `harness` for every method; returns results.json's content (also written).

  log_clip(method, i, frames): called with each rollout video written (TensorBoard / W&B images).

  reuse_dir / reuse_key: a method whose reuse_dir/methods/<m>.json carries reuse_key(m) (same policy
  inputs, same evaluation config) is copied from there with its videos instead of evaluated again."""
  e = config.eval
  policy_dir, out_dir = pathlib.Path(policy_dir), pathlib.Path(out_dir)
  methods = wm_config.methods(config) if methods is None else methods
  results = {}
  it = progress(methods, total=len(methods), desc="methods") if progress is not None else methods
  for m in it:
    done = out_dir / rundir.EVAL_METHODS_DIR / f"{m}.json"
    key = reuse_key(m) if reuse_key is not None else None
    prev = reuse_dir / rundir.EVAL_METHODS_DIR / f"{m}.json" if reuse_dir is not None else None
    if not done.exists() and key is not None and prev is not None and prev.exists() \
        and json.loads(prev.read_text()).get("reuse_key") == key:  # same policy, same episodes: reuse
      clips = [c.name for c in (reuse_dir / rundir.VIDEOS).glob(f"{m}_*") if re.fullmatch(rf"{re.escape(m)}_\d+", c.stem)]
      pipeline.link_outputs(reuse_dir, out_dir, [*(f"{rundir.VIDEOS}/{c}" for c in clips),
                                                 f"{rundir.EVAL_METHODS_DIR}/{m}.json"])
    record = json.loads(done.read_text()) if done.exists() else None
    if record is not None and (key is None or record.get("reuse_key") == key):  # done with this policy
      results[m] = {k: v for k, v in record.items() if k != "reuse_key"}
      continue
    if not (policy_dir / m / policy_lib.META_FILE).exists():
      raise FileNotFoundError(f"no trained policy for method {m!r} in {policy_dir / m}: the policy stage "
                              f"trains the methods of eval.methods (re-run it with run.overwrite=True if "
                              f"eval.methods changed)")
    policy = policy_lib.load_policy(policy_dir / m)
    out = harness(policy, num_episodes=e.num_episodes, seed=e.seed, batch_size=e.batch_size,
                  num_videos=e.num_videos)
    success, length = np.asarray(out["success"], bool), np.asarray(out["length"], np.int64)
    if success.shape != (e.num_episodes,) or length.shape != (e.num_episodes,):
      raise ValueError(f"the evaluation harness returned success {success.shape} / length {length.shape} "
                       f"for method {m!r}, expected [{e.num_episodes}] each")
    videos = out.get("videos")
    for i, clip in enumerate([] if videos is None else videos):
      video.write_video(np.asarray(clip, np.uint8), out_dir / rundir.VIDEOS / f"{m}_{i}", scale=2)
      if log_clip is not None:
        log_clip(m, i, np.asarray(clip, np.uint8))
    results[m] = {"success": success.tolist(), "length": length.tolist()}
    workdir.write_json(done, {**results[m], **({"reuse_key": key} if key is not None else {})})
    if log is not None:
      s = stats.success_summary(success)
      log(m, {"success_rate": s["success_rate"], "ci_low": s["ci95"][0], "ci_high": s["ci95"][1]})
  full = {"num_episodes": e.num_episodes, "seed": e.seed, "methods": results}
  workdir.write_json(out_dir / rundir.RESULTS_JSON, full)
  return full


@pipeline.stage("evaluate", sections=("seed", "sim", "data", "policy", "eval"), deps=("policy",), per_method=True)
def run(ctx) -> dict:
  harness = sim_harness(ctx.config, progress=ctx.progress)  # a bar over each method's episode batches
  res = evaluate_methods(ctx.config, ctx.input_dir("policy"), ctx.out_dir, harness,
                         log=lambda m, v: ctx.log.write(f"evaluate.{m}", 0, v), progress=ctx.progress,
                         reuse_dir=None if ctx.rerun else ctx.workdir / ctx.name,  # the last complete one
                         reuse_key=lambda m: pipeline.method_fingerprint(ctx.config, ctx.name, m),
                         log_clip=lambda m, i, clip: ctx.log.clip("evaluate", f"rollout_{m}_{i}", clip))
  return {m: stats.success_summary(r["success"]) for m, r in res["methods"].items()}
