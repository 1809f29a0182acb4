"""The run configuration: one ml_collections tree, built here, checked here.

The config files (`wmdagger_jax/configs/<task>.py`) call `base_config()`, set the task's values, pick
a variant ("tiny" for two CPU cores and CI, "gpu" for one H100) and return the result;
`validate_config` is run on it by the pipeline before any stage starts, so a wrong key, a wrong type,
an impossible value or a missing input file stops the run at once with the field's dotted name and
what was expected.

Sections (each stage reads its own, docs/design.md):
  sim, data, tokenizer, world_model, synthesis, filter, policy, eval, run.

The packaged config files are in `wmdagger_jax/configs/` (`--config push:tiny`); the command line
that loads them, applies `--config.KEY=VALUE` overrides and reports errors in one line is
`wmdagger_jax/cli.py`.
"""

from __future__ import annotations

import difflib
import math
import os
import re
from typing import Any, Callable, Iterable

import ml_collections

STAGES = ("collect", "tokenizer", "world_model", "synthesize", "filter", "policy", "evaluate", "report")
TASKS = ("push", "pick_place", "insert", "fold")
# tasks whose scripted expert reads its phase from the state (task.expert_phase), so that DAgger's
# labeller can label the states a policy visits; tests/test_baselines.py checks the list
DAGGER_TASKS = ("push", "pick_place", "insert")
# Diagnostics of the world model's frames (stages/policy.py), not rows of the paper's tables: the same
# clips and labels as oracle_wm with the simulator's frames through the tokenizer round trip, or with
# every recovery frame replaced by the real pivot frame I_m.
DIAGNOSTIC_METHODS = ("oracle_wm_roundtrip", "copy_pivot")
# In the order of the report's tables (report.MAIN_ORDER, then the ablations in report.ABLATION_ORDER):
# the order of every task's default eval.methods and of --help.
METHODS = (
    "bc", "dmd", "wm_dagger", "wm_dagger_no_play", "wm_dagger_no_filter", "wm_dagger_no_dir",
    "dagger_oracle", "oracle_wm",
) + DIAGNOSTIC_METHODS


def default_methods(task: str) -> str:
  """eval.methods a task's config starts from: every method of the paper's tables (no diagnostics),
  less dagger_oracle where the task's expert cannot label the states a policy visits (not in
  DAGGER_TASKS; baselines/dagger.py)."""
  return ",".join(m for m in METHODS if m not in DIAGNOSTIC_METHODS and (m != "dagger_oracle" or task in DAGGER_TASKS))


def base_config() -> ml_collections.ConfigDict:
  """Every key the pipeline knows, with the gpu-sized defaults. Variants shrink it.

  The gpu sizes are set so that the main comparison (eval.methods=bc,wm_dagger on push) runs end to
  end in under ten minutes on one GPU (issue 7): measured 458 s on an H200 on 2026-12-13 (RESULTS.md,
  BENCHMARKS.md). The stage times that set them, measured on an H100 the same day at 64 px: collect
  81 s, tokenizer 43 s (1000 steps), world model 24.5 steps/s at 384 x 8 with patch 1 (640 tokens a
  clip), synthesis 57 s and filter 49 s for 1500 clips. At 128 px and 512 x 12 the stages before the
  policy alone took longer than ten minutes; larger budgets (image_size=(128, 128),
  world_model.steps=20000, ...) are one override away."""
  c = ml_collections.ConfigDict()
  c.name = "push"  # names the default workdir: runs/<name>_<variant> (letters, digits, '_', '-', '.')
  c.variant = "gpu"
  c.seed = 0

  c.sim = ml_collections.ConfigDict(dict(
      task="push",
      image_size=(64, 64),       # (H, W) of the eye-in-hand camera, pixels (the budget: base_config's docstring)
      fovy_deg=75.0,             # vertical field of view of the pinhole camera, degrees
      control_dt=0.05,           # seconds per control step (the policy/action rate)
      substeps=10,               # physics substeps per control step (lax.scan)
      max_episode_steps=120,     # control steps before an episode times out
      num_envs=256,              # environments stepped together when collecting
      demo_noise=0.01,           # metres of waypoint noise in scripted demos (human-like variation)
      timing_noise=0.15,         # relative jitter of the expert's segment durations
      objects="seen",            # pick_place object variants drawn: "seen" (3), "unseen" (2) or "all"
  ))
  c.data = ml_collections.ConfigDict(dict(
      num_demos=20,              # few-shot task demos D kept (successful only)
      play_steps=6000,           # control steps of goal-agnostic play data D_P (5 min at 20 Hz)
      play_episode_steps=200,    # play data is cut into episodes of this many steps
      # fraction of play segments that keep their orientation (pure translations, like the corrective
      # clips; 0 = every segment turns to a random yaw, as before 2026-12-15)
      play_hold_orientation=0.5,
      context_frames=2,          # p: clean context frames for the world model
      future_frames=16,          # q: frames the world model predicts per call (2k: the clip in one call)
      action_mode="relative",    # policy actions: "relative" (inv(T_t) @ T_target) or "absolute"
      rotation_repr="6d",        # policy rotation: "6d" or "quat"
  ))
  c.tokenizer = ml_collections.ConfigDict(dict(
      downsample=4,              # spatial factor image -> latent grid (4 or 8)
      latent_channels=8,
      base_channels=64,
      kl_weight=1e-6,
      edge_weight=0.1,           # image-gradient L1 term (perceptual-free sharpness)
      steps=1500,
      batch_size=64,
      learning_rate=2e-4,
      warmup_steps=200,
      recon="l1",                # per-pixel reconstruction loss: "l1" or "l2"
      weight_decay=0.0,
      ema_decay=0.999,           # EMA of the weights; the EMA weights are the ones used downstream
      # the EMA as the normalised average of the weights after each update (Adam's bias correction,
      # training/state.py): the initialisation gets no weight. False: the plain EMA from the init
      ema_bias_correction=True,
      checkpoint_every=0,        # steps between checkpoints; 0 = steps / 5 rounded up (training/loop.py)
  ))
  c.world_model = ml_collections.ConfigDict(dict(
      use_play_data=True,        # False = the "w/o play data" ablation
      patch_size=2,              # latent patch side
      hidden_size=384,
      depth=8,
      num_heads=6,
      mlp_ratio=4.0,
      condition="action2image",  # "action2image" ([dO, dD, g]) or "plucker" ([o x d, d, g])
      condition_frame="anchor",  # vectors of the ray map in "world" (the paper) or "anchor" camera frame
      # action2image's per-pixel ray shift dD: "unit" (the paper: (d' - d) / |d' - d|, a direction only,
      # 0 for a pure translation) or "raw" (d' - d: its length grows with the rotation)
      ray_shift="raw",
      # The [t, q, g] that places each frame's camera: "pose" (the frame's own recorded EE pose and
      # gripper: the ray map of frame i describes image i) or "action" (action[i], the target commanded
      # after frame i = roughly the pose of frame i+1: one step ahead of its image; kept to measure it).
      condition_source="pose",
      cond_injection="concat",   # "concat" (channels, GE-Sim), "add" (after patch embedding) or "both"
      attention="full",          # "full" spatio-temporal attention or "factorized" (spatial, then temporal)
      attention_impl="auto",     # "auto" (cuDNN flash attention on a GPU in bf16, XLA otherwise) or "xla"
      steps=3000,
      batch_size=64,
      learning_rate=3e-4,
      warmup_steps=500,
      weight_decay=0.01,
      grad_clip=1.0,
      ema_decay=0.999,
      ema_bias_correction=True,
      timestep_sampling="logit_normal",  # "logit_normal" (SD3) or "uniform"
      logit_mean=0.0,
      logit_std=1.0,
      loss_weighting="none",     # w(lambda): "none" or "logit_normal"
      sampler="euler",           # "euler" or "heun"
      sample_steps=8,
      # classifier-free guidance on the ray map: train with the condition dropped for this fraction of
      # clips, sample with v = v_null + guidance (v_cond - v_null) (1 = no guidance)
      cond_dropout=0.0,
      guidance=1.0,
      dtype="bfloat16",          # compute dtype; parameters stay float32
      checkpoint_every=0,        # 0 = steps / 5 rounded up
      sample_every=2000,
  ))
  c.synthesis = ml_collections.ConfigDict(dict(
      num_samples=1500,          # synthesised clips (before filtering)
      deviation_steps=8,         # k: deviation steps, then k recovery steps
      min_angle_deg=120.0,       # angle(v_d, next expert motion) >= this; 0 = "w/o Dir." ablation
      rotation_deviation_deg=0.0,  # optional rotational deviation (6-DoF tasks); 0 = translation only
      # each clip's step = the mean expert step x a scale uniform in [deviation_scale_min, 1]: 1 (the
      # paper) deviates every clip the full k steps; below 1, a mix of deviation sizes
      deviation_scale_min=1.0,
      batch_size=256,            # clips per batched world-model call
      shard_size=512,            # clips per shard written (restart skips complete shards)
      continuation_steps=15,     # expert steps after m appended to each D_virtual clip (>= policy.horizon - 1)
      ground_truth=True,         # replay the simulator from sim_state at m (sim demos) for fidelity / P-R
      # Box every deviation stays in: "sim" (the sim task's reachable TCP box, for sim data), "none",
      # or six comma-separated numbers "x0,y0,z0,x1,y1,z1" (metres, world frame) for your robot.
      workspace="sim",
  ))
  c.filter = ml_collections.ConfigDict(dict(
      encoder="auto",            # "auto" (dinov2 if weights given, else fallback), "dinov2", or a fallback name
      dinov2_weights="",         # path to facebook/dinov2-small model.safetensors
      fallback="tokenizer",      # encoder used without DINOv2 weights
      threshold="mean",          # "mean", "quantile", "fixed" or "none" (= the "w/o Filter" ablation)
      quantile=0.5,
      value=0.0,
      # the filter stage stops when it keeps fewer than ceil(this x the clips) (0: never): a filter
      # that keeps nothing would make WM-DAgger plain BC under another name
      min_kept_fraction=0.01,
      batch_size=256,
      # Ground truth: a clip truly diverges if PSNR(terminal, true terminal) < a threshold: with
      # divergence="auto" (the tokenizer's own PSNR on the true terminal frames) - divergence_margin_db
      # (6 dB: an error RMS over twice the tokenizer's; meaningful at any world-model fidelity), with
      # "absolute" divergence_psnr dB.
      divergence="auto",
      divergence_margin_db=6.0,
      divergence_psnr=22.0,
      # encoders measured against sim ground truth (also "dinov2_random": AUROC 0.68 on 2026-12-13)
      candidates="pixels,tokenizer,dinov2",
  ))
  c.policy = ml_collections.ConfigDict(dict(
      horizon=16,                # H: actions per predicted chunk
      execute_steps=8,           # actions executed before re-planning
      head="mse",                # "mse" (the paper) or "flow" (GR00T-style flow matching head)
      flow_steps=4,
      use_proprio=False,
      encoder_channels=(32, 64, 128, 256),
      hidden_size=512,
      steps=3000,
      batch_size=128,
      learning_rate=3e-4,
      warmup_steps=300,
      weight_decay=1e-4,
      augment_shift=4,           # pixels of random shift augmentation
      color_jitter=0.1,
      grad_clip=1.0,
      ema_decay=0.999,           # the EMA weights are the ones saved for acting
      ema_bias_correction=True,
      checkpoint_every=0,        # 0 = steps / 5 rounded up
      dagger_rounds=3,           # dagger_oracle: rounds of rollouts relabelled by the scripted expert
      dagger_episodes=64,        # dagger_oracle: policy rollouts per round
  ))
  c.eval = ml_collections.ConfigDict(dict(
      methods=default_methods("push"),  # the base task's; each task's config sets its own
      num_episodes=256,
      batch_size=256,            # episodes stepped together (CPU: keep <= 256, docs/simulation.md)
      seed=12345,                # initial states shared by every method
      num_videos=4,
  ))
  c.run = ml_collections.ConfigDict(dict(
      stages="all",              # "all" or a comma-separated subset of STAGES, in pipeline order
      overwrite=False,           # re-run a stage whose config changed (its old outputs are replaced)
      rerun="",                  # comma-separated stages to build again though complete (repair a damaged one)
      log_every=50,
      progress=True,
      wandb=False,               # also log to Weights & Biases (pip install 'wmdagger_jax[wandb]'); off by default
      wandb_project="wmdagger_jax",
  ))
  return c


def apply_tiny(c: ml_collections.ConfigDict) -> None:
  """Shrinks every section so the whole pipeline runs on two CPU cores in about ten minutes.

  Measured end to end 2026-12-13 (`time python -m wmdagger_jax.train --config configs/push.py:tiny`):
  12 min 15 s wall and 1,156 CPU-s on an idle 2-core machine; 39.5 min wall, 1,163 CPU-s (user+sys)
  with the 2 cores shared with 3 other jobs (load 5-11). CPU-s per
  stage: collect 123 (two MJX compiles ~40 each), tokenizer 185, world_model 481 (~2 a step),
  synthesize 86, filter 7, policy 210 (2 x 600 steps, ~0.17 a step), evaluate 62 (one MJX compile
  for both methods), report 0.3. An idle 2-core machine needs between CPU-s / 2 (~10 min) and CPU-s.
  Trade-offs: the policy keeps 600 steps (BC must learn: loss 0.14, 13/32 closed-loop successes
  there; ~0.8 and 0 % at 150 steps); the world model gets 200 steps and is under-trained (held-out
  PSNR 16.7 dB, below copying the last frame, 21.1 dB, and blind to its actions): it shows the
  pipeline runs, not the paper's result. Fewer world-model steps is the next cut if time must go."""
  c.variant = "tiny"
  c.sim.update(image_size=(64, 64), num_envs=32, max_episode_steps=80)
  c.data.update(num_demos=5, play_steps=1200, play_episode_steps=100, future_frames=4)
  # batch 16 (32 before) at the same 300 steps: half the compute; 300 x 16 frames are ~3 passes over
  # the ~1,500 frames of demos + play
  c.tokenizer.update(downsample=4, latent_channels=4, base_channels=16, steps=300, batch_size=16,
                     warmup_steps=20, ema_decay=0.99)
  # 200 steps (600 before: ~10 min alone on 2 cores, the whole budget); sample_every = steps: no
  # mid-training sample images (each a generation pass), only the final ones. Size and batch stay
  # (bench.SIZES["tiny"] mirrors them)
  c.world_model.update(patch_size=2, hidden_size=128, depth=4, num_heads=4, steps=200, batch_size=16, warmup_steps=20,
                       sample_every=200, ema_decay=0.99, dtype="float32")
  # 64 clips (128 before): 2 world-model batches; the filter keeps about half of them
  c.synthesis.update(num_samples=64, deviation_steps=4, batch_size=32, shard_size=64)
  c.filter.update(batch_size=64, candidates="pixels,tokenizer")
  c.policy.update(encoder_channels=(16, 32, 64, 64), hidden_size=256, steps=600, batch_size=64,
                  warmup_steps=50, ema_decay=0.99,
                  dagger_rounds=1, dagger_episodes=8)
  # on CPU the sim caps envs per jitted call at 8 (sim.expert.safe_batch: XLA:CPU deadlocks); the
  # evaluation compiles one closed-loop rollout for both methods and their videos
  c.eval.update(methods="bc,wm_dagger", num_episodes=32, batch_size=16, num_videos=2)
  c.run.log_every = 20


def get_variant(c: ml_collections.ConfigDict, arg: str | None) -> ml_collections.ConfigDict:
  """Applies the variant named by `arg` ("gpu" default, "tiny") and locks the config."""
  arg = (arg or "gpu").strip()
  if arg == "tiny":
    apply_tiny(c)
  elif arg != "gpu":
    raise ValueError(f"unknown config variant {arg!r}; expected 'tiny' or 'gpu'")
  c.lock()
  return c


# ----------------------------------------------------------------------------------------------------
# Validation


def _positive_int(v):
  return isinstance(v, int) and not isinstance(v, bool) and v > 0, "a positive integer"


def _nonneg_int(v):
  return isinstance(v, int) and not isinstance(v, bool) and v >= 0, "a non-negative integer"


def _positive(v):
  return isinstance(v, (int, float)) and math.isfinite(v) and v > 0, "a positive finite number"


def _nonneg(v):
  return isinstance(v, (int, float)) and math.isfinite(v) and v >= 0, "a non-negative finite number"


def _in_range(lo, hi):
  def check(v):
    return isinstance(v, (int, float)) and not isinstance(v, bool) and lo <= v <= hi, f"a number in [{lo}, {hi}]"
  return check


def _finite(v):
  return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v), "a finite number"


def _ema_decay(v):
  ok = isinstance(v, (int, float)) and not isinstance(v, bool) and 0.0 <= v < 1.0
  return ok, "a number in [0.0, 1.0) (at 1.0 the EMA weights used downstream stay the initialisation)"


def _run_name(v):
  ok = isinstance(v, str) and re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]*", v) is not None and ".." not in v
  return ok, "a plain name of letters, digits, '_', '-' and '.' (no '/' or '..': it names runs/<name>_<variant>)"


def _stage_list(v):
  return v == "" or _csv_of(STAGES)(v)[0], "'' or a comma-separated list of " + ", ".join(STAGES)


def parse_workspace(v):
  """synthesis.workspace -> "sim", None, or (lo [3], hi [3]); ValueError naming the problem."""
  if v == "sim":
    return "sim"
  if v == "none":
    return None
  try:
    x = [float(s) for s in str(v).split(",")]
  except ValueError:
    x = []
  if len(x) != 6 or not all(math.isfinite(a) for a in x) or not all(x[i] < x[i + 3] for i in range(3)):
    raise ValueError(f"synthesis.workspace={v!r}: expected 'sim', 'none' or 'x0,y0,z0,x1,y1,z1' (metres) "
                     f"with x0 < x1, y0 < y1, z0 < z1")
  return (tuple(x[:3]), tuple(x[3:]))


def _workspace(v):
  try:
    parse_workspace(v)
    return True, ""
  except ValueError:
    return False, "'sim', 'none' or six comma-separated numbers x0,y0,z0,x1,y1,z1 with x0 < x1, y0 < y1, z0 < z1"


def _one_of(*options):
  def check(v):
    expected = "one of " + ", ".join(repr(o) for o in options)
    if v not in options and isinstance(v, str):
      close = difflib.get_close_matches(v, [o for o in options if isinstance(o, str)], n=1)
      expected += f" (did you mean {close[0]!r}?)" if close else ""
    return v in options, expected
  return check


def _image_size(v):
  ok = (isinstance(v, (tuple, list)) and len(v) == 2
        and all(isinstance(x, int) and x >= 16 and x % 8 == 0 for x in v))
  return ok, "a pair (H, W) of integers >= 16, each a multiple of 8"


def _int_tuple(v):
  ok = isinstance(v, (tuple, list)) and len(v) > 0 and all(isinstance(x, int) and x > 0 for x in v)
  return ok, "a non-empty tuple of positive integers"


def _csv_of(options):
  def check(v):
    items = [s.strip() for s in str(v).split(",") if s.strip()]
    return bool(items) and all(s in options for s in items), "a comma-separated list of " + ", ".join(options)
  return check


def _stages(v):
  if v == "all":
    return True, ""
  return _csv_of(STAGES)(v)[0], "'all' or a comma-separated list of " + ", ".join(STAGES)


_RULES: dict[str, Callable[[Any], tuple[bool, str]]] = {
    "seed": _nonneg_int,
    "name": _run_name,
    "variant": _one_of("tiny", "gpu"),
    "sim.task": _one_of(*TASKS),
    "sim.image_size": _image_size,
    "sim.fovy_deg": _in_range(10.0, 170.0),
    "sim.control_dt": _positive,
    "sim.substeps": _positive_int,
    "sim.max_episode_steps": _positive_int,
    "sim.num_envs": _positive_int,
    "sim.demo_noise": _nonneg,
    "sim.timing_noise": _in_range(0.0, 0.9),
    "sim.objects": _one_of("seen", "unseen", "all"),
    "data.num_demos": _positive_int,
    "data.play_steps": _nonneg_int,
    "data.play_episode_steps": _positive_int,
    "data.play_hold_orientation": _in_range(0.0, 1.0),
    "data.context_frames": _positive_int,
    "data.future_frames": _positive_int,
    "data.action_mode": _one_of("relative", "absolute"),
    "data.rotation_repr": _one_of("6d", "quat"),
    "tokenizer.downsample": _one_of(4, 8),
    "tokenizer.latent_channels": _positive_int,
    "tokenizer.base_channels": _positive_int,
    "tokenizer.kl_weight": _nonneg,
    "tokenizer.edge_weight": _nonneg,
    "tokenizer.steps": _positive_int,
    "tokenizer.batch_size": _positive_int,
    "tokenizer.learning_rate": _positive,
    "tokenizer.warmup_steps": _nonneg_int,
    "tokenizer.recon": _one_of("l1", "l2"),
    "tokenizer.weight_decay": _nonneg,
    "tokenizer.ema_decay": _ema_decay,
    "tokenizer.checkpoint_every": _nonneg_int,
    "world_model.patch_size": _positive_int,
    "world_model.hidden_size": _positive_int,
    "world_model.depth": _positive_int,
    "world_model.num_heads": _positive_int,
    "world_model.mlp_ratio": _positive,
    "world_model.condition": _one_of("action2image", "plucker"),
    "world_model.condition_frame": _one_of("world", "anchor"),
    "world_model.ray_shift": _one_of("unit", "raw"),
    "world_model.condition_source": _one_of("pose", "action"),
    "world_model.cond_injection": _one_of("concat", "add", "both"),
    "world_model.attention": _one_of("full", "factorized"),
    "world_model.attention_impl": _one_of("auto", "xla"),
    "world_model.steps": _positive_int,
    "world_model.batch_size": _positive_int,
    "world_model.learning_rate": _positive,
    "world_model.warmup_steps": _nonneg_int,
    "world_model.weight_decay": _nonneg,
    "world_model.grad_clip": _positive,
    "world_model.ema_decay": _ema_decay,
    "world_model.timestep_sampling": _one_of("logit_normal", "uniform"),
    "world_model.logit_mean": _finite,
    "world_model.logit_std": _positive,
    "world_model.loss_weighting": _one_of("none", "logit_normal"),
    "world_model.sampler": _one_of("euler", "heun"),
    "world_model.sample_steps": _positive_int,
    "world_model.cond_dropout": _in_range(0.0, 0.5),
    "world_model.guidance": _in_range(0.0, 10.0),
    "world_model.dtype": _one_of("bfloat16", "float32"),
    "world_model.checkpoint_every": _nonneg_int,
    "world_model.sample_every": _positive_int,
    "synthesis.num_samples": _positive_int,
    "synthesis.deviation_steps": _positive_int,
    "synthesis.min_angle_deg": _in_range(0.0, 180.0),
    "synthesis.rotation_deviation_deg": _in_range(0.0, 90.0),
    "synthesis.deviation_scale_min": _in_range(0.01, 1.0),
    "synthesis.batch_size": _positive_int,
    "synthesis.shard_size": _positive_int,
    "synthesis.continuation_steps": _nonneg_int,
    "synthesis.workspace": _workspace,
    "filter.encoder": _one_of("auto", "dinov2", "tokenizer", "pixels"),
    "filter.fallback": _one_of("tokenizer", "pixels"),
    "filter.threshold": _one_of("mean", "quantile", "fixed", "none"),
    "filter.quantile": _in_range(0.0, 1.0),
    "filter.value": _finite,
    "filter.min_kept_fraction": _in_range(0.0, 1.0),
    "filter.batch_size": _positive_int,
    "filter.divergence": _one_of("auto", "absolute"),
    "filter.divergence_psnr": _positive,
    "filter.divergence_margin_db": _positive,
    "filter.candidates": _csv_of(("pixels", "tokenizer", "dinov2", "dinov2_random")),
    "policy.horizon": _positive_int,
    "policy.execute_steps": _positive_int,
    "policy.head": _one_of("mse", "flow"),
    "policy.flow_steps": _positive_int,
    "policy.encoder_channels": _int_tuple,
    "policy.hidden_size": _positive_int,
    "policy.steps": _positive_int,
    "policy.batch_size": _positive_int,
    "policy.learning_rate": _positive,
    "policy.warmup_steps": _nonneg_int,
    "policy.weight_decay": _nonneg,
    "policy.augment_shift": _nonneg_int,
    "policy.color_jitter": _in_range(0.0, 1.0),
    "policy.grad_clip": _positive,
    "policy.ema_decay": _ema_decay,
    "policy.checkpoint_every": _nonneg_int,
    "policy.dagger_rounds": _positive_int,
    "policy.dagger_episodes": _positive_int,
    "eval.methods": _csv_of(METHODS),
    "eval.num_episodes": _positive_int,
    "eval.batch_size": _positive_int,
    "eval.seed": _nonneg_int,
    "eval.num_videos": _nonneg_int,
    "run.stages": _stages,
    "run.rerun": _stage_list,
    "run.log_every": _positive_int,
}

# Keys holding a path to an input file: checked at start (validate_config), so that a wrong path stops
# the run before any stage trains. An empty string means "not given". key -> what the file is.
FILE_KEYS: dict[str, str] = {
    "filter.dinov2_weights": "facebook/dinov2-small's model.safetensors, or '' for the fallback encoder",
}

# Relations between fields: (message, predicate).
_RELATIONS: tuple[tuple[str, Callable[[Any], bool]], ...] = (
    ("policy.execute_steps must be <= policy.horizon", lambda c: c.policy.execute_steps <= c.policy.horizon),
    ("world_model.hidden_size must be divisible by world_model.num_heads",
     lambda c: c.world_model.hidden_size % c.world_model.num_heads == 0),
    ("world_model.guidance != 1 needs world_model.cond_dropout > 0 (an unconditional model to guide from)",
     lambda c: c.world_model.guidance == 1.0 or c.world_model.cond_dropout > 0),
    ("world_model.warmup_steps must be < world_model.steps",
     lambda c: c.world_model.warmup_steps < c.world_model.steps),
    ("tokenizer.warmup_steps must be < tokenizer.steps", lambda c: c.tokenizer.warmup_steps < c.tokenizer.steps),
    ("policy.warmup_steps must be < policy.steps", lambda c: c.policy.warmup_steps < c.policy.steps),
    ("sim.image_size must be divisible by tokenizer.downsample * world_model.patch_size",
     lambda c: all(s % (c.tokenizer.downsample * c.world_model.patch_size) == 0 for s in c.sim.image_size)),
    ("synthesis.continuation_steps must be >= policy.horizon - 1 (complete action chunks in D_virtual)",
     lambda c: c.synthesis.continuation_steps >= c.policy.horizon - 1),
    ("filter.dinov2_weights must be set when filter.encoder='dinov2'",
     lambda c: c.filter.encoder != "dinov2" or bool(c.filter.dinov2_weights)),
    ("data.play_episode_steps must be > data.context_frames + data.future_frames",
     lambda c: c.data.play_episode_steps > c.data.context_frames + c.data.future_frames),
    (f"eval.methods: dagger_oracle needs a task whose expert can label any state (one of "
     f"{', '.join(DAGGER_TASKS)}; the others' phase machines cannot follow a policy, baselines/dagger.py)",
     lambda c: "dagger_oracle" not in methods(c) or c.sim.task in DAGGER_TASKS),
    ("run.rerun must name only stages that run.stages selects",
     lambda c: set(rerun_stages(c)) <= set(selected_stages(c))),
)


def _flatten(tree, prefix=""):
  for key, value in tree.items():
    path = f"{prefix}{key}"
    if isinstance(value, (ml_collections.ConfigDict, dict)):
      yield from _flatten(value, path + ".")
    else:
      yield path, value


def flatten(config) -> dict[str, Any]:
  """Dotted-name view of a config: {"world_model.depth": 12, ...}."""
  return dict(_flatten(config))


def suggest(name: str, candidates: Iterable[str]) -> str:
  """" (did you mean X?)" for the candidate closest to `name`, or ""."""
  close = difflib.get_close_matches(str(name), list(candidates), n=1)
  return f" (did you mean {close[0]}?)" if close else ""


def _check_keys(config, template, prefix="") -> Iterable[str]:
  keys, expected = set(config.keys()), set(template.keys())
  for k in sorted(keys - expected):
    yield f"unknown config key {prefix}{k!s}" + suggest(f"{prefix}{k}", (f"{prefix}{e}" for e in expected))
  for k in sorted(expected - keys):
    yield f"missing config key {prefix}{k!s}"
  for k in sorted(keys & expected):
    a, b = config[k], template[k]
    if isinstance(b, (ml_collections.ConfigDict, dict)):
      if not isinstance(a, (ml_collections.ConfigDict, dict)):
        yield f"config key {prefix}{k} must be a section, got {type(a).__name__}"
      else:
        yield from _check_keys(a, b, f"{prefix}{k}.")
    elif type(a) is not type(b) and not (isinstance(b, float) and isinstance(a, int) and not isinstance(a, bool)):
      if not (isinstance(b, tuple) and isinstance(a, list)):
        yield (f"config key {prefix}{k} has type {type(a).__name__}, expected {type(b).__name__} "
               f"(like the default {b!r})")


class ConfigError(ValueError):
  """A config value a user set is wrong; the message names every offending field, one a line
  (`problems` holds them: the command line prints them on one line)."""

  def __init__(self, problems: str | Iterable[str]):
    self.problems = [problems] if isinstance(problems, str) else list(problems)
    super().__init__("invalid config:\n  " + "\n  ".join(self.problems))


def _check_files(flat: dict[str, Any]) -> Iterable[str]:
  for key, what in FILE_KEYS.items():
    value = flat.get(key)
    if value and not os.path.isfile(os.path.expanduser(str(value))):
      yield f"{key}={value!r}: no such file (expected {what})"


def validate_config(config) -> None:
  """Raises ConfigError naming each wrong key, type or value, and each input file (FILE_KEYS) that does
  not exist, before any work starts."""
  problems = list(_check_keys(config, base_config()))
  if not problems:
    flat = flatten(config)
    for path, rule in _RULES.items():
      ok, expected = rule(flat[path])
      if not ok:
        problems.append(f"{path}={flat[path]!r} is invalid: expected {expected}")
  if not problems:
    problems += [msg for msg, pred in _RELATIONS if not pred(config)]
    problems += list(_check_files(flatten(config)))
  if problems:
    raise ConfigError(problems)


def selected_stages(config) -> tuple[str, ...]:
  """The stages `run.stages` selects, in pipeline order."""
  if config.run.stages == "all":
    return STAGES
  wanted = {s.strip() for s in config.run.stages.split(",") if s.strip()}
  return tuple(s for s in STAGES if s in wanted)


def rerun_stages(config) -> tuple[str, ...]:
  """The stages `run.rerun` names (built again though complete), in pipeline order."""
  wanted = {s.strip() for s in config.run.rerun.split(",") if s.strip()}
  return tuple(s for s in STAGES if s in wanted)


def methods(config) -> tuple[str, ...]:
  return tuple(s.strip() for s in config.eval.methods.split(",") if s.strip())
