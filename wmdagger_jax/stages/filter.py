"""Stage `filter`: the consistency-guided filter over the synthesised clips, and D_virtual.

Inputs: collect/demos, tokenizer/ + world_model/ (the "tokenizer" encoder), synthesize/ (plan, shards).
Outputs (out_dir):
  d_virtual/      RLDS dataset of the kept clips' recovery phases (`rollout.virtual_episode`),
                  source="virtual", meta: similarity, pivot, direction, encoder, ...
  filter.npz      similarity [N], keep [N] (for the encoder that filtered)
  filter.json     encoder, threshold statistics and, for sim demos, the ground truth evaluation:
                  world-model fidelity per frame index (PSNR/SSIM of Î_j vs the simulator's frame) and,
                  for each candidate encoder (`filter.candidates`), precision/recall of rejecting truly
                  divergent clips, the AUROC of the similarity at ranking them and its Spearman
                  correlation with the terminal PSNR.
  figures/        fidelity.png, similarity_vs_psnr.png

Divergence (ground truth): a clip truly diverges when PSNR(Î_2k, true frame after a'_2k) is below a
threshold: its terminal frame, which the filter judges, is wrong against the simulator's own
rendering of the same actions from the same state. The threshold is, with `filter.divergence` =
"absolute", `filter.divergence_psnr` dB, or with "auto" (the default) the tokenizer's mean PSNR on
those true terminal frames minus `filter.divergence_margin_db` (6 dB: an error RMS twice the
tokenizer's own), so that "diverges"
means "far worse than the latent space allows" at any world-model fidelity (an absolute 22 dB marks
every clip of an early world model as divergent, leaving precision/recall/AUROC undefined).
"""

from __future__ import annotations

import math
import pathlib
import shutil

import jax
import numpy as np

from wmdagger_jax import pipeline
from wmdagger_jax import report as wm_report
from wmdagger_jax.aggregation import filtering, rollout


def _make_encoder(name, config, wm_bundle):
  if name == "dinov2_random":  # the measured non-fallback: DINOv2's architecture, random weights
    from flax import nnx

    from wmdagger_jax.models import dinov2
    make = lambda: dinov2.Dinov2(dinov2.Dinov2Config(), rngs=nnx.Rngs(config.seed))  # noqa: E731
    graphdef = nnx.graphdef(nnx.eval_shape(make))
    state = jax.jit(lambda: nnx.state(make()))()
    fn = jax.jit(dinov2.embed_fn, static_argnums=0)
    return filtering.Encoder(name, lambda x: fn(graphdef, state, jax.numpy.asarray(x)))
  wm, params = wm_bundle() if name == "tokenizer" else (None, None)
  return filtering.make_encoder(name, dinov2_weights=config.filter.dinov2_weights, world_model=wm,
                                vae_params=None if params is None else params["tokenizer"])


def auroc(score, positive) -> float | None:
  """P(score of a random positive > score of a random negative), ties 1/2 (Mann-Whitney U)."""
  from scipy import stats
  score, positive = np.asarray(score, np.float64), np.asarray(positive, bool)
  n_pos, n_neg = positive.sum(), (~positive).sum()
  if n_pos == 0 or n_neg == 0:
    return None
  ranks = stats.rankdata(score)
  return float((ranks[positive].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def fidelity(frames, true_frames) -> dict:
  """Per frame index j = 1..2k: mean PSNR (dB) and SSIM of frames [N, 2k, H, W, 3] vs the simulator's
  true_frames (same shape); plus the means over the recovery phase j = k+1..2k (the frames D_virtual
  keeps) and over the deviation phase j = 1..k."""
  from wmdagger_jax.models.world_model import ssim
  k = frames.shape[1] // 2
  ps = rollout.psnr(frames, true_frames)  # [N, 2k]
  ss = np.asarray([float(ssim(jax.numpy.asarray(frames[:, j], np.float32) / 255.0,
                              jax.numpy.asarray(true_frames[:, j], np.float32) / 255.0))
                   for j in range(frames.shape[1])])
  return {"psnr_per_frame": ps.mean(0).round(3).tolist(), "ssim_per_frame": ss.round(4).tolist(),
          "terminal_psnr_mean": float(ps[:, -1].mean()), "recovery_psnr_mean": float(ps[:, k:].mean()),
          "recovery_ssim_mean": float(ss[k:].mean()), "deviation_psnr_mean": float(ps[:, :k].mean())}


def fidelity_sources(frames, true_frames, pivot_frames, wm_bundle=None, batch: int = 256) -> dict:
  """`fidelity` of every source of frames for the same plans, against the simulator's true_frames
  [N, 2k, H, W, 3]:
    world_model  the synthesised frames Î_1..Î_2k;
    copy_pivot   the real pivot frame I_m (pivot_frames [N, H, W, 3]) at every j: no generation at all;
    tokenizer    the tokenizer's round trip decode(encode(true frame)): the ceiling of any world model
                 in this latent space (needs wm_bundle).
  The DMD-style generator's frames are scored the same way by the policy stage (baselines/dmd.py)."""
  out = {"world_model": fidelity(frames, true_frames),
         "copy_pivot": fidelity(np.broadcast_to(pivot_frames[:, None], true_frames.shape), true_frames)}
  if wm_bundle is not None:
    from wmdagger_jax.stages.world_model import reconstruct
    wm, params = wm_bundle()
    flat = true_frames.reshape((-1,) + true_frames.shape[2:])
    out["tokenizer"] = fidelity(reconstruct(wm, params, flat, batch).reshape(true_frames.shape), true_frames)
  return out


def divergence_threshold(f, true_terminal, wm_bundle, batch: int = 256) -> tuple[float, float | None]:
  """(threshold dB, the tokenizer's mean PSNR on true_terminal [N, H, W, 3] or None) per the module
  docstring's definition."""
  if f.divergence == "absolute":
    return float(f.divergence_psnr), None
  from wmdagger_jax.stages.world_model import reconstruct
  wm, params = wm_bundle()
  ceiling = float(rollout.psnr(reconstruct(wm, params, true_terminal, batch), true_terminal).mean())
  return ceiling - float(f.divergence_margin_db), ceiling


def evaluate_candidates(config, names, terminal, real, true_terminal, wm_bundle) -> dict:
  f = config.filter
  mode = f.threshold if f.threshold != "none" else "mean"  # "none" rejects nothing: judge at the mean
  term_psnr = rollout.psnr(terminal, true_terminal)
  threshold, ceiling = divergence_threshold(f, true_terminal, wm_bundle)
  bad = term_psnr < threshold
  from scipy import stats
  out = {"divergence_psnr": threshold, "tokenizer_psnr_true_terminal": ceiling,
         "num_truly_divergent": int(bad.sum()), "num_clips": int(len(bad)),
         "threshold_mode_for_evaluation": mode, "candidates": {}, "_sims": {}}
  for name in names:
    if name == "dinov2" and not f.dinov2_weights:
      out["candidates"][name] = {"skipped": "no filter.dinov2_weights"}
      continue
    enc = _make_encoder(name, config, wm_bundle)
    sim = filtering.similarities(enc, terminal, real, f.batch_size)
    keep, st = filtering.filter_clips(sim, mode, quantile=f.quantile, value=f.value)
    pr = filtering.precision_recall(~keep, bad)
    rho = stats.spearmanr(sim, term_psnr).statistic if len(sim) > 2 else None
    out["candidates"][name] = {**pr, "auroc_good": auroc(sim, ~bad), "spearman_sim_psnr": None if rho is None
                               or not np.isfinite(rho) else float(rho), "threshold": st["threshold"]}
    out["_sims"][name] = sim
  out["_term_psnr"] = term_psnr
  return out


def _figures(fig_dir, fid, cand):
  from matplotlib.figure import Figure  # no pyplot: the caller's (a notebook's) backend is left alone
  fig_dir.mkdir(parents=True, exist_ok=True)
  fig = Figure(figsize=(8, 3))
  ax = fig.subplots(1, 2)
  wm_report.plot_fidelity(ax, fid.get("sources", {"world_model": fid}))
  fig.tight_layout()
  fig.savefig(fig_dir / "fidelity.png", dpi=100)
  sims = cand["_sims"]
  if sims:
    fig = Figure(figsize=(3.2 * len(sims), 3))
    axes = fig.subplots(1, len(sims), squeeze=False)
    for a, (name, s) in zip(axes[0], sims.items()):
      a.scatter(cand["_term_psnr"], s, s=6)
      a.axvline(cand["divergence_psnr"], color="r", lw=0.8)
      a.set(xlabel="terminal PSNR vs truth (dB)", ylabel="cos sim to I_m", title=name)
    fig.tight_layout()
    fig.savefig(fig_dir / "similarity_vs_psnr.png", dpi=100)


def check_similarities(sim, encoder: str) -> None:
  """StageError naming how many clips have a NaN/inf similarity [N] and why."""
  bad = ~np.isfinite(sim)
  if bad.any():
    raise pipeline.StageError(
        f"filter: {int(bad.sum())} of {len(sim)} clips have a non-finite similarity (NaN/inf) under the "
        f"{encoder!r} encoder: its embeddings of those clips are not finite (non-finite encoder weights or "
        f"latents). A mean threshold over them is NaN and keeps no clip, which would make WM-DAgger plain BC; "
        f"check filter.encoder / filter.dinov2_weights and the tokenizer stage's outputs")


def check_kept(keep, f) -> None:
  """StageError when the filter keeps fewer than ceil(filter.min_kept_fraction x N) of the N clips."""
  n, kept = len(keep), int(np.sum(keep))
  need = math.ceil(f.min_kept_fraction * n)
  if kept < need:
    raise pipeline.StageError(
        f"filter: kept {kept} of {n} clips, fewer than filter.min_kept_fraction={f.min_kept_fraction} x {n} "
        f"= {need} (filter.threshold={f.threshold!r}, filter.value={f.value}): WM-DAgger would train on the "
        f"demos alone, BC under another name. Change filter.threshold / filter.value, or lower "
        f"filter.min_kept_fraction (0 turns the check off)")


def run_filter(config, demos, synth_dir, out_dir, wm_bundle) -> dict:
  from wmdagger_jax.data import rlds
  f, s = config.filter, config.synthesis
  synth_dir, out_dir = pathlib.Path(synth_dir), pathlib.Path(out_dir)
  with np.load(synth_dir / "plan.npz") as z:
    plan = {k: z[k] for k in z.files}
  n = len(plan["pivot"])
  shards = rollout.read_shards(synth_dir / "shards", -(-n // s.shard_size))
  frames = shards["frames"]  # [N, 2k, H, W, 3]
  if not np.array_equal(shards["rows"], np.arange(n)):
    raise ValueError(f"the shards in {synth_dir} do not cover the plan's {n} clips in order")
  terminal, real = frames[:, -1], rollout.real_frames(demos, plan)
  name = filtering.resolve_encoder(f)
  enc = _make_encoder(name, config, wm_bundle)
  sim = filtering.similarities(enc, terminal, real, f.batch_size)
  check_similarities(sim, name)
  keep, stats = filtering.filter_clips(sim, f.threshold, quantile=f.quantile, value=f.value)
  check_kept(keep, f)
  np.savez(out_dir / "filter.npz", similarity=sim, keep=keep)

  kept = np.flatnonzero(keep)
  virtual = [rollout.virtual_episode(demos[plan["episode"][r]], plan, r, frames[r], continuation=s.continuation_steps,
                                     similarity=sim[r], encoder=name) for r in kept]
  d_virtual = out_dir / "d_virtual"
  if d_virtual.exists():  # an interrupted earlier attempt: the filter is recomputed whole
    shutil.rmtree(d_virtual)
  if virtual:
    rlds.write_episodes(str(d_virtual), virtual)
  summary = {"encoder": name, **stats, "num_virtual_episodes": len(virtual),
             "virtual_frames": int(sum(len(v["image"]) for v in virtual))}
  report = {"summary": summary}
  if "true_frames" in shards:
    sources = fidelity_sources(frames, shards["true_frames"], real, wm_bundle, f.batch_size)
    fid = {**sources["world_model"], "sources": sources}
    names = [x.strip() for x in f.candidates.split(",") if x.strip()]
    cand = evaluate_candidates(config, names, terminal, real, shards["true_frames"][:, -1], wm_bundle)
    _figures(out_dir / "figures", fid, cand)
    pr_used = filtering.precision_recall(~keep, cand["_term_psnr"] < cand["divergence_psnr"])
    report["ground_truth"] = {"fidelity": fid, "filter_used": pr_used,
                              **{k: v for k, v in cand.items() if not k.startswith("_")}}
    summary.update(terminal_psnr=round(fid["terminal_psnr_mean"], 3), precision=pr_used["precision"],
                   recall=pr_used["recall"])
    summary["ground_truth"] = {  # flattened into report.md's stage table
        "psnr_frame_1": fid["psnr_per_frame"][0], "psnr_frame_2k": fid["psnr_per_frame"][-1],
        "ssim_frame_1": fid["ssim_per_frame"][0], "ssim_frame_2k": fid["ssim_per_frame"][-1],
        **{f"recovery_psnr_{name}": round(v["recovery_psnr_mean"], 3) for name, v in sources.items()},
        "truly_divergent": cand["num_truly_divergent"], "divergence_psnr": round(cand["divergence_psnr"], 3),
        **{name: {k: c[k] for k in ("precision", "recall", "auroc_good", "spearman_sim_psnr") if k in c}
           for name, c in cand["candidates"].items() if "skipped" not in c}}
  pipeline.write_json_atomic(out_dir / "filter.json", report)
  return summary


@pipeline.stage("filter", sections=("seed", "sim", "data", "tokenizer", "world_model", "synthesis", "filter"),
                deps=("collect", "tokenizer", "world_model", "synthesize"))
def run(ctx) -> dict:
  from wmdagger_jax.stages.synthesize import load_demos
  from wmdagger_jax.stages.world_model import load_world_model
  cache = {}

  def wm_bundle():
    if "wm" not in cache:
      wm, params, _, _ = load_world_model(ctx.input_dir("world_model"), ctx.input_dir("tokenizer"))
      cache["wm"] = (wm, params)
    return cache["wm"]

  demos = load_demos(ctx.input_dir("collect"))
  return run_filter(ctx.config, demos, ctx.input_dir("synthesize"), ctx.out_dir, wm_bundle)
