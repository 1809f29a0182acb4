"""The filter's evaluation against the simulator's ground truth (sim demos only): how true the
synthesised frames are, and how well each candidate encoder's similarity tells divergent clips.

Divergence (ground truth): a clip truly diverges when PSNR(Î_2k, true frame after a'_2k) is below a
threshold: its terminal frame, which the filter judges, is wrong against the simulator's own
rendering of the same actions from the same state. The threshold is, with `filter.divergence` =
"absolute", `filter.divergence_psnr` dB, or with "auto" (the default) the tokenizer's mean PSNR on
those true terminal frames minus `filter.divergence_margin_db` (6 dB: an error RMS twice the
tokenizer's own), so that "diverges" means "far worse than the latent space allows" at any
world-model fidelity (an absolute 22 dB marks every clip of an early world model as divergent,
leaving precision/recall/AUROC undefined). A "pixels" tokenizer (tokenizer.kind) is exact, so its
ceiling is no bar: "auto" then uses `filter.divergence_psnr` as "absolute" does.

`ground_truth(...)` is filter.json's "ground_truth": world-model fidelity per frame index (PSNR/SSIM
of Î_j vs the simulator's frame, and how much of the frame's true change from I_m it carries,
`change_fidelity`, for every frame source), and for each candidate encoder
(`filter.candidates`) precision/recall of rejecting truly divergent clips, the AUROC of the
similarity at ranking them and its Spearman correlation with the terminal PSNR.
"""

from __future__ import annotations

import concurrent.futures
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from scipy import stats

from wmdagger_jax import parallel, plots
from wmdagger_jax.aggregation import filtering, objects, rollout
from wmdagger_jax.models import dinov2
from wmdagger_jax.models.world_model import ssim


def make_encoder(name: str, config, wm_bundle) -> filtering.Encoder:
  """The filter encoder `name` (filtering.ENCODERS, or "dinov2_random": DINOv2's architecture with
  random weights from config.seed, a measured non-fallback); wm_bundle() -> (WorldModel, params) is
  called for the tokenizer encoder only."""
  if name == "dinov2_random":
    make = lambda: dinov2.Dinov2(dinov2.Dinov2Config(), rngs=nnx.Rngs(config.seed))  # noqa: E731
    graphdef = nnx.graphdef(nnx.eval_shape(make))
    state = jax.jit(lambda: nnx.state(make()))()
    fn = jax.jit(dinov2.embed_fn, static_argnums=0)
    return filtering.Encoder(name, lambda x: fn(graphdef, state, jnp.asarray(x)))
  wm, params = wm_bundle() if name == "tokenizer" else (None, None)
  return filtering.make_encoder(name, dinov2_weights=config.filter.dinov2_weights, world_model=wm,
                                vae_params=None if params is None else params["tokenizer"])


def auroc(score, positive) -> float | None:
  """P(score of a random positive > score of a random negative), ties 1/2 (Mann-Whitney U)."""
  score, positive = np.asarray(score, np.float64), np.asarray(positive, bool)
  n_pos, n_neg = positive.sum(), (~positive).sum()
  if n_pos == 0 or n_neg == 0:
    return None
  ranks = stats.rankdata(score)
  return float((ranks[positive].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def change_fidelity(sources: dict, true_frames, pivot_frames, frame_indices=None,
                    sigma: float | None = None, pool=None) -> dict:
  """How much of each frame's true change from the pivot frame I_m each source's frames carry, per
  frame index j (all of them, or `frame_indices`): with c = Î_j - I_m and t = I_j - I_m (the
  simulator's), all images first blurred by a Gaussian of `sigma` px (default H / 32: 2 px at 64 px;
  0 = none), so that a source's own blur does not count as change (on the tiny push run a copy of I_m
  blurred by 1.5 px scores 0.24 unblurred, 0.06 at 2 px; the truth blurred so 0.75 and 0.94),
    change_gain    sum_n <c, t> / sum_n |t|^2, the least-squares slope of the frames' change on the true
                   change: 0 for copies of I_m, 1 for the truth, below 1 for a frame that moves too
                   little or blurs what moves;
    change_cosine  the mean over clips (where |t| > 0) of cos(c, t): whether it moves the right way.
  Pooled over the recovery frames j = k+1..2k (of those given) too. PSNR does not tell these apart: a
  frame that stays near I_m scores well wherever the true change is small. sources {name: frames
  [N, 2k, H, W, 3] uint8, or [N, H, W, 3]: one frame a clip held at every j, blurred once (a copy of
  I_m)}, true_frames [N, 2k, H, W, 3], pivot_frames [N, H, W, 3]; the truth and the pivots are blurred
  once for all sources, one frame index at a time. pool: a concurrent.futures executor the sources of a
  frame index are scored on (OpenCV's blur and numpy's sums release the GIL; each source's figures are
  its own, the same with or without it). Returns {name: entries}."""
  import cv2  # lazy, as the data readers' (its import is slow)
  two_k = true_frames.shape[1]
  k = two_k // 2
  js = range(two_k) if frame_indices is None else list(frame_indices)
  sigma = true_frames.shape[2] / 32 if sigma is None else float(sigma)
  blur = lambda x: np.asarray(x, np.float32) if sigma <= 0 else np.stack(  # noqa: E731
      [cv2.GaussianBlur(np.asarray(f, np.float32), (0, 0), sigma) for f in x])
  run = map if pool is None else pool.map
  m = blur(pivot_frames).reshape(len(pivot_frames), -1)
  acc = {name: {"gain": {}, "cos": {}, "num": 0.0, "den": 0.0, "cs": []} for name in sources}
  fixed = [name for name, f in sources.items() if np.ndim(f) == 4]
  held = dict(zip(fixed, run(lambda name: blur(sources[name]).reshape(len(m), -1) - m, fixed)))
  for j in js:
    t = blur(true_frames[:, j]).reshape(len(m), -1) - m
    tt = (t * t).sum(1, dtype=np.float64)
    moved = tt > 0

    def score(name, j=j, t=t, tt=tt, moved=moved):  # one source at frame index j: only acc[name] changes
      a = acc[name]
      c = held[name] if name in held else blur(sources[name][:, j]).reshape(len(m), -1) - m
      dot, cc = (c * t).sum(1, dtype=np.float64), (c * c).sum(1, dtype=np.float64)
      a["gain"][j] = float(dot.sum() / tt.sum()) if tt.sum() > 0 else None
      cj = dot[moved] / np.sqrt(np.maximum(tt[moved] * cc[moved], 1e-12))
      a["cos"][j] = float(cj.mean()) if len(cj) else None
      if j >= k:
        a["num"], a["den"] = a["num"] + dot.sum(), a["den"] + tt.sum()
        a["cs"].append(cj)

    list(run(score, sources))
  per = lambda d: [None if d.get(j) is None else round(d[j], 4) for j in range(two_k)]  # noqa: E731
  out = {}
  for name, a in acc.items():
    cs = np.concatenate(a["cs"]) if a["cs"] else np.zeros(0)
    out[name] = {"change_gain_per_frame": per(a["gain"]), "change_cosine_per_frame": per(a["cos"]),
                 "recovery_change_gain": float(a["num"] / a["den"]) if a["den"] > 0 else None,
                 "recovery_change_cosine": float(cs.mean()) if len(cs) else None}
  return out


def frame_ssim(a, b) -> float:
  """Mean SSIM (`world_model.ssim`) of uint8 frames a and b [N, H, W, 3]: sent to the device as they are
  (a quarter of float32's bytes) and scaled to [0, 1] there."""
  return float(ssim(jnp.asarray(a).astype(jnp.float32) / 255.0, jnp.asarray(b).astype(jnp.float32) / 255.0))


def fidelity(frames, true_frames) -> dict:
  """Per frame index j = 1..2k: mean PSNR (dB) and SSIM of frames [N, 2k, H, W, 3] vs the simulator's
  true_frames (same shape); plus the means over the recovery phase j = k+1..2k (the frames D_virtual
  keeps) and over the deviation phase j = 1..k."""
  k = frames.shape[1] // 2
  ps = rollout.psnr(frames, true_frames)  # [N, 2k]
  ss = np.asarray([frame_ssim(frames[:, j], true_frames[:, j]) for j in range(frames.shape[1])])
  return {"psnr_per_frame": ps.mean(0).round(3).tolist(), "ssim_per_frame": ss.round(4).tolist(),
          "terminal_psnr_mean": float(ps[:, -1].mean()), "recovery_psnr_mean": float(ps[:, k:].mean()),
          "recovery_ssim_mean": float(ss[k:].mean()), "deviation_psnr_mean": float(ps[:, :k].mean())}


def recovery_fidelity(frames, true_frames, pivot_frames=None, classes=None) -> dict:
  """`fidelity` of the recovery frames frames[:, k:] alone against true_frames [N, 2k, H, W, 3] (the
  deviation entries None: for a source that makes no deviation frames, the DMD-style generator); with
  the pivot frames I_m [N, H, W, 3], `change_fidelity`'s entries of those frames too; with the scene's
  objects.ColourClasses, "objects": `objects.object_fidelity` of the recovery frames."""
  k = frames.shape[1] // 2
  ps = rollout.psnr(frames[:, k:], true_frames[:, k:])  # [N, k]
  ss = [frame_ssim(frames[:, j], true_frames[:, j]) for j in range(k, 2 * k)]
  out = {"psnr_per_frame": [None] * k + ps.mean(0).round(3).tolist(),
         "ssim_per_frame": [None] * k + np.round(ss, 4).tolist(), "terminal_psnr_mean": float(ps[:, -1].mean()),
         "recovery_psnr_mean": float(ps.mean()), "recovery_ssim_mean": float(np.mean(ss))}
  if pivot_frames is not None:
    out.update(change_fidelity({"frames": frames}, true_frames, pivot_frames, range(k, 2 * k))["frames"])
  if classes is not None:
    out["objects"] = objects.object_fidelity(frames[:, k:], true_frames[:, k:], classes)
  return out


def fidelity_sources(frames, true_frames, pivot_frames, wm_bundle=None, batch: int = 256, classes=None,
                     reprojected=None, composited=None, tokenizer_frames=None, seconds: dict | None = None) -> dict:
  """`fidelity` of every source of frames for the same plans, against the simulator's true_frames
  [N, 2k, H, W, 3]:
    world_model  the synthesised frames Î_1..Î_2k;
    copy_pivot   the real pivot frame I_m (pivot_frames [N, H, W, 3]) at every j: no generation at all;
    tokenizer    the tokenizer's round trip decode(encode(true frame)): the ceiling of any world model
                 in this latent space (tokenizer_frames: the caller's `round_trip` of true_frames, or
                 made here with wm_bundle);
    reproject    I_m reprojected to each pose through the table's plane (reprojected [N, 2k, H, W, 3],
                 aggregation/reproject.py, when given): geometry alone, no learning;
    reproject_wm the same with the world model's frames in the reprojection's holes (composited, when
                 given; the frames of wm_dagger_reproject).
  Each with `change_fidelity`'s entries (the truth and the pivots blurred once for all of them) and, with
  the scene's objects.ColourClasses, "objects": `objects.object_fidelity` of its recovery frames
  Î_{k+1..2k} (the truth labelled once for all of them). The DMD-style generator's frames are scored by
  `recovery_fidelity` (baselines/dmd.py). seconds: a dict that receives the wall seconds of each part."""
  seconds = {} if seconds is None else seconds
  t0 = time.time()

  def lap(part: str) -> None:
    nonlocal t0
    seconds[part], t0 = round(time.time() - t0, 2), time.time()

  sources = {"world_model": frames, "copy_pivot": np.broadcast_to(pivot_frames[:, None], true_frames.shape)}
  if reprojected is not None:
    sources["reproject"] = reprojected
  if composited is not None:
    sources["reproject_wm"] = composited
  if tokenizer_frames is None and wm_bundle is not None:
    tokenizer_frames = round_trip(true_frames, wm_bundle, batch)
    lap("tokenizer_round_trip")
  if tokenizer_frames is not None:
    sources["tokenizer"] = tokenizer_frames
  names = list(sources)
  # the sources are scored side by side on the host's CPUs (numpy, OpenCV and JAX release the GIL); each
  # source's figures are computed as they would be alone
  with concurrent.futures.ThreadPoolExecutor(max_workers=min(len(names), parallel.host_cpus())) as pool:
    out = dict(zip(names, pool.map(lambda name: fidelity(sources[name], true_frames), names)))
    lap("psnr_ssim")
    change = change_fidelity({**sources, "copy_pivot": pivot_frames}, true_frames, pivot_frames, pool=pool)
    out = {name: {**out[name], **change[name]} for name in names}
    lap("change")
    if classes is not None:
      k = true_frames.shape[1] // 2
      truth_labels = objects.label_map(true_frames[:, k:], classes)
      found = pool.map(lambda name: objects.object_fidelity(sources[name][:, k:], true_frames[:, k:], classes,
                                                            truth_labels=truth_labels), names)
      for name, objs in zip(names, found):
        out[name]["objects"] = objs
      lap("objects")
  return out


def round_trip(frames, wm_bundle, batch: int = 256) -> np.ndarray:
  """uint8 frames [..., H, W, 3] through the world model's tokenizer, decode(encode(frame)), `batch` frames a
  call (wm_bundle() -> (WorldModel, params))."""
  wm, params = wm_bundle()
  frames = np.asarray(frames)
  flat = frames.reshape((-1,) + frames.shape[-3:])
  return wm.reconstruct(params, flat, batch).reshape(frames.shape)


def divergence_threshold(f, true_terminal, wm_bundle, batch: int = 256,
                         terminal_round_trip=None) -> tuple[float, float | None]:
  """(threshold dB, the tokenizer's mean PSNR on true_terminal [N, H, W, 3] or None) per the module
  docstring's definition (f: the filter config section); terminal_round_trip: `round_trip` of
  true_terminal when the caller has it."""
  if f.divergence == "absolute":
    return float(f.divergence_psnr), None
  wm, _ = wm_bundle()
  if wm.spec.tokenizer.kind == "pixels":  # an exact round trip (100 dB): no ceiling to measure from
    return float(f.divergence_psnr), None
  if terminal_round_trip is None:
    terminal_round_trip = round_trip(true_terminal, wm_bundle, batch)
  ceiling = float(rollout.psnr(terminal_round_trip, true_terminal).mean())
  return ceiling - float(f.divergence_margin_db), ceiling


def spearman(a, b) -> float | None:
  """Spearman's rank correlation of a and b [N] over the entries where both are finite (None with
  fewer than 3 such, or where it is undefined: a constant input)."""
  a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
  ok = np.isfinite(a) & np.isfinite(b)
  if ok.sum() < 3:
    return None
  rho = stats.spearmanr(a[ok], b[ok]).statistic
  return float(rho) if np.isfinite(rho) else None


def evaluate_candidates(config, names, terminal, real, true_terminal, wm_bundle, known=None,
                        clip_objects=None, terminal_round_trip=None) -> dict:
  """Precision/recall, AUROC and Spearman of each candidate encoder in `names` on the clips with
  terminal frames [N, H, W, 3], the real pivot frames `real` and the true terminal frames; the
  keys starting with "_" hold arrays for the figures (similarities per encoder, terminal PSNR).
  known: {encoder name: similarities [N]} already computed on these clips (the filter's own encoder),
  used instead of building and running that encoder again. clip_objects: (object names [C], each clip's
  recovery-frame IoU [N, C], `per_clip`'s) adds "spearman_sim_object_iou" {object: rho} per candidate:
  whether the similarity ranks the clips by where their objects went. terminal_round_trip:
  `divergence_threshold`'s."""
  f = config.filter
  mode = f.threshold if f.threshold != "none" else "mean"  # "none" rejects nothing: judge at the mean
  term_psnr = rollout.psnr(terminal, true_terminal)
  threshold, ceiling = divergence_threshold(f, true_terminal, wm_bundle, terminal_round_trip=terminal_round_trip)
  bad = term_psnr < threshold
  out = {"divergence_psnr": threshold, "tokenizer_psnr_true_terminal": ceiling,
         "num_truly_divergent": int(bad.sum()), "num_clips": int(len(bad)),
         "threshold_mode_for_evaluation": mode, "candidates": {}, "_sims": {}}
  for name in names:
    if name == "dinov2" and not f.dinov2_weights:
      out["candidates"][name] = {"skipped": "no filter.dinov2_weights"}
      continue
    if known and name in known:
      sim = np.asarray(known[name])
    else:
      sim = filtering.similarities(make_encoder(name, config, wm_bundle), terminal, real, f.batch_size)
    keep, st = filtering.filter_clips(sim, mode, quantile=f.quantile, value=f.value)
    pr = filtering.precision_recall(~keep, bad)
    out["candidates"][name] = {**pr, "auroc_good": auroc(sim, ~bad), "spearman_sim_psnr": spearman(sim, term_psnr),
                               "threshold": st["threshold"]}
    if clip_objects is not None:
      obj_names, iou = clip_objects
      out["candidates"][name]["spearman_sim_object_iou"] = {
          str(o): spearman(sim, iou[:, c]) for c, o in enumerate(obj_names)}
    out["_sims"][name] = sim
  out["_term_psnr"] = term_psnr
  return out


def figures(fig_dir, fid, cand) -> None:
  """fig_dir/fidelity.png (PSNR/SSIM per frame, a curve per source) and similarity_vs_psnr.png."""
  from matplotlib.figure import Figure  # lazy: matplotlib's import is slow; no pyplot: the caller's backend stays
  fig_dir = pathlib.Path(fig_dir)
  fig_dir.mkdir(parents=True, exist_ok=True)
  fig = Figure(figsize=(8, 3))
  ax = fig.subplots(1, 2)
  plots.plot_fidelity(ax, fid.get("sources", {"world_model": fid}))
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


def per_clip(frames, true_frames, classes=None) -> dict[str, np.ndarray]:
  """Each clip's PSNR (dB) against the simulator: "true_terminal_psnr" [N] (Î_2k) and
  "true_recovery_psnr" [N] (the mean over Î_{k+1..2k}, the frames D_virtual keeps), for filter.npz; with
  the scene's objects.ColourClasses also "true_recovery_object_iou" [N, C] (objects.per_clip_iou of those
  frames) and "object_names" [C]."""
  k = frames.shape[1] // 2
  ps = rollout.psnr(frames[:, k:], true_frames[:, k:])  # [N, k]: one pass, the terminal frame is its last
  out = {"true_terminal_psnr": ps[:, -1].astype(np.float32), "true_recovery_psnr": ps.mean(axis=1).astype(np.float32)}
  if classes is not None and classes.names:
    out["true_recovery_object_iou"] = objects.per_clip_iou(frames[:, k:], true_frames[:, k:], classes)
    out["object_names"] = np.asarray(classes.names)
  return out


def ground_truth(config, frames, true_frames, real, keep, wm_bundle, fig_dir, known=None, clip_objects=None,
                 reprojected=None, composited=None) -> dict:
  """filter.json's "ground_truth" for the clips' frames [N, 2k, H, W, 3], the simulator's
  true_frames, the real pivot frames [N, H, W, 3] and the filter's keep [N] (known, clip_objects: as
  `evaluate_candidates` takes them; reprojected, composited: `fidelity_sources`'); writes the figures. Its
  "seconds" holds the wall seconds of the frame sources' fidelity ("sources", and its parts:
  `fidelity_sources`' seconds), the candidates' and the figures. The tokenizer's round trip of the true
  frames is made once, for the sources' table and the divergence threshold."""
  f = config.filter
  t0 = time.time()
  parts = {}
  rt = round_trip(true_frames, wm_bundle, f.batch_size) if wm_bundle is not None else None
  if rt is not None:
    parts["tokenizer_round_trip"] = round(time.time() - t0, 2)
  sources = fidelity_sources(frames, true_frames, real, None, f.batch_size,
                             objects.task_colour_classes(config.sim.task), reprojected=reprojected,
                             composited=composited, tokenizer_frames=rt, seconds=parts)
  fid = {**sources["world_model"], "sources": sources}
  t1 = time.time()
  names = [x.strip() for x in f.candidates.split(",") if x.strip()]
  cand = evaluate_candidates(config, names, frames[:, -1], real, true_frames[:, -1], wm_bundle, known, clip_objects,
                             terminal_round_trip=None if rt is None else rt[:, -1])
  t2 = time.time()
  figures(fig_dir, fid, cand)
  pr_used = filtering.precision_recall(~keep, cand["_term_psnr"] < cand["divergence_psnr"])
  seconds = {"sources": round(t1 - t0, 2), "sources_parts": parts, "candidates": round(t2 - t1, 2),
             "figures": round(time.time() - t2, 2)}
  return {"fidelity": fid, "filter_used": pr_used, **{k: v for k, v in cand.items() if not k.startswith("_")},
          "seconds": seconds}


def summary_of(gt: dict) -> dict:
  """The filter stage summary's entries of a `ground_truth` dict (flattened into report.md's table)."""
  fid, pr = gt["fidelity"], gt["filter_used"]
  return {"terminal_psnr": round(fid["terminal_psnr_mean"], 3), "precision": pr["precision"], "recall": pr["recall"],
          "ground_truth": {
              "psnr_frame_1": fid["psnr_per_frame"][0], "psnr_frame_2k": fid["psnr_per_frame"][-1],
              "ssim_frame_1": fid["ssim_per_frame"][0], "ssim_frame_2k": fid["ssim_per_frame"][-1],
              **{f"recovery_psnr_{name}": round(v["recovery_psnr_mean"], 3) for name, v in fid["sources"].items()},
              **{f"recovery_change_gain_{name}": round(v["recovery_change_gain"], 4)
                 for name, v in fid["sources"].items() if v.get("recovery_change_gain") is not None},
              **{f"recovery_objects_{name}": {c: {"iou": o["iou"], "missing": o["missing_fraction"]}
                                              for c, o in v["objects"].items()}
                 for name, v in fid["sources"].items() if "objects" in v},
              "truly_divergent": gt["num_truly_divergent"], "divergence_psnr": round(gt["divergence_psnr"], 3),
              **{name: {k: c[k] for k in ("precision", "recall", "auroc_good", "spearman_sim_psnr",
                                          "spearman_sim_object_iou") if k in c}
                 for name, c in gt["candidates"].items() if "skipped" not in c}}}
