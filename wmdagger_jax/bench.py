"""Benchmarks, one command each, printing the device and one JSON line per figure:

  python -m wmdagger_jax.bench world_model --size tiny|gpu [--image-size 64] [--attention-impl cudnn|xla,jax]
                                           [--profile DIR]
  python -m wmdagger_jax.bench synthesis   --config push:gpu --num_clips 1500 [--replay] [--reproject]
                                           (synthesis + filter; the sim's replay, the reprojection)
  python -m wmdagger_jax.bench sim         --task push --envs 1024 4096 --image 64 --steps 50 [--no-palm-contacts] [--ls-iterations N]
  python -m wmdagger_jax.bench policy      --config push:gpu [--batch 256]
  python -m wmdagger_jax.bench dinov2      [--batch 256] [--dtype bfloat16] [--attention-impl auto,xla]

world_model is self-contained (no tfds / mujoco / ml_collections import): random latents and random
valid actions.
  train: steps/s, clips/s and MFU of the jitted world-model train step (the stage's loss, optimiser,
         EMA and NaN guard). FLOPs: analytic count of the DiT's matmuls (models.dit.flops_per_clip,
         x3 for forward + backward), and XLA's own count (compiled.cost_analysis()) beside it.
         MFU = analytic FLOPs / s / peak (989e12 dense bf16 for H100/H200 SXM).
         --profile DIR: a jax.profiler trace of a few steps, summed per HLO instruction and kind
         (profiling.py): the share of attention, matmuls, reductions (norms), elementwise work
         (AdaLN), layout copies, and the busy fraction (the rest: host work and launch gaps). XLA's
         GPU command buffers are turned off first, so that the trace shows each kernel.
  sample: generated frames/s of WorldModel.rollout for B clips x 2k frames (VAE encode of the context,
         ray maps, Euler steps, VAE decode: the synthesis stage's call).
synthesis: aggregation/benchmark.py (plan, world-model rollout, filter encoders; the simulator's replay and
  the filter stage's reprojection when asked) for a config.
sim: env-steps/s of the MJX scene with the eye-in-hand JAX renderer, the scripted expert acting.
policy: latency of one action chunk at batch 1 (jitted, warm: median and 99th percentile of single
  calls) and chunks/s at --batch, for the config's policy with random weights; with --episodes > 0 also
  the closed-loop evaluation harness's episodes/s (MJX, the config's task).
dinov2: images/s of DINOv2 ViT-S/14 at 224 px (random weights; the filter's encoder), per --dtype.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from wmdagger_jax import geometry, parallel, profiling
from wmdagger_jax.data import windows
from wmdagger_jax.models import dinov2, layers
from wmdagger_jax.models.dit import DiTSpec, VideoDiT, count_params, flops_per_clip
from wmdagger_jax.models.tokenizer import LatentStats, TokenizerSpec
from wmdagger_jax.models.world_model import WorldModel, WorldModelSpec, condition_channels, flow_training_loss
from wmdagger_jax.training import policy as policy_training
from wmdagger_jax.training.state import create_train_state, make_optimizer
from wmdagger_jax.training.steps import make_train_step

# Mirrors config.base_config(variant=...) (tests/models/test_world_model.py checks they agree): ml_collections
# is not installed on the GPU machine, so the benchmark does not import the config module.
SIZES = {
    "gpu": dict(image_size=64, downsample=4, latent_channels=8, base_channels=64, patch_size=2, hidden_size=384,
                depth=8, num_heads=6, mlp_ratio=4.0, context_frames=2, future_frames=16, batch_size=64,
                sample_batch=256, deviation_steps=8, sample_steps=8, dtype="bfloat16"),
    # the gpu size of BENCHMARKS.md's first world-model figures: 128 px, 512 x 12, patch 2
    "gpu128": dict(image_size=128, downsample=8, latent_channels=8, base_channels=64, patch_size=2,
                   hidden_size=512, depth=12, num_heads=8, mlp_ratio=4.0, context_frames=2, future_frames=8,
                   batch_size=64, sample_batch=256, deviation_steps=8, sample_steps=8, dtype="bfloat16"),
    "tiny": dict(image_size=64, downsample=4, latent_channels=4, base_channels=16, patch_size=4, hidden_size=128,
                 depth=4, num_heads=4, mlp_ratio=4.0, context_frames=2, future_frames=4, batch_size=16,
                 sample_batch=32, deviation_steps=4, sample_steps=8, dtype="float32"),
}

PEAK_FLOPS = {"H100": 989e12, "H200": 989e12, "A100": 312e12}


def peak_flops(device) -> float | None:
  kind = getattr(device, "device_kind", "")
  for name, f in PEAK_FLOPS.items():
    if name in kind:
      return f
  return None


def _camera(size):
  f = 0.5 * size / np.tan(np.deg2rad(75.0) / 2)
  return geometry.pinhole(np.array([[f, 0, size / 2], [0, f, size / 2], [0, 0, 1]], np.float32), size, size)


def _actions(rng, b, t):
  """Random walks of valid actions [b, t, 8] (unit quaternions), a few mm per step."""
  pos = np.cumsum(rng.normal(0, 0.005, (b, t, 3)), axis=1) + np.array([0, 0, 0.3])
  aa = np.cumsum(rng.normal(0, 0.02, (b, t, 3)), axis=1)
  ang = np.linalg.norm(aa, axis=-1, keepdims=True)
  q = np.concatenate([np.cos(ang / 2), np.sin(ang / 2) * aa / np.maximum(ang, 1e-9)], -1)
  return np.concatenate([pos, q, np.ones((b, t, 1))], -1).astype(np.float32)


def build(size: str, image_size=None, attention_impl=None, attention="full", cond_injection="concat", dtype=None,
          overrides=None, reproject_condition=False):
  s = dict(SIZES[size])
  unknown = set(overrides or {}) - set(s)
  if unknown:
    raise ValueError(f"unknown size keys {sorted(unknown)}; expected some of {sorted(s)}")
  s.update(overrides or {})
  img = image_size or s["image_size"]
  dt = dtype or s["dtype"]
  f = s["downsample"]
  tok = TokenizerSpec(f, s["latent_channels"], s["base_channels"], dt)
  plane_z = 0.0 if reproject_condition else None  # world_model.reproject_condition
  dit = DiTSpec(latent_channels=s["latent_channels"], latent_hw=(img // f, img // f),
                cond_channels=condition_channels(s["latent_channels"], reproject_condition),
                num_frames=s["context_frames"] + s["future_frames"], patch_size=s["patch_size"],
                hidden_size=s["hidden_size"], depth=s["depth"], num_heads=s["num_heads"], mlp_ratio=s["mlp_ratio"],
                cond_injection=cond_injection, attention=attention, dtype=dt, attention_impl=attention_impl)
  spec = WorldModelSpec(s["context_frames"], s["future_frames"], (img, img), tok, dit, reproject_plane_z=plane_z)
  return s, spec, WorldModel(spec, LatentStats.identity(s["latent_channels"]), np.ones(7, np.float32))


def _time(fn, n):
  jax.block_until_ready(fn())
  t = time.perf_counter()
  for _ in range(n):
    out = fn()
  jax.block_until_ready(out)
  return (time.perf_counter() - t) / n


def bench_train(size, steps=20, profile_dir=None, profile_steps=5, **kw) -> dict:
  """Steps/s and MFU of the world-model train step; with `profile_dir` also where its time goes
  (profiling.profile over `profile_steps` traced steps, the trace left in `profile_dir`)."""
  s, spec, wm = build(size, **kw)
  b, t = s["batch_size"], spec.dit.num_frames
  cam, he = _camera(spec.image_size[0]), jnp.eye(4)
  graphdef, params = nnx.split(VideoDiT(spec.dit, rngs=nnx.Rngs(0)), nnx.Param)

  def loss_fn(p, batch, rng):
    cond = wm.scaled_conditions(batch["actions"], cam, he, batch["latents"][:, :spec.context_frames])
    return flow_training_loss(nnx.merge(graphdef, p), batch["latents"], cond, rng, context_frames=spec.context_frames)

  opt, _ = make_optimizer(1e-4, 10**6, 10)
  step = make_train_step(loss_fn, opt)
  rng = np.random.default_rng(0)
  batch = {"latents": jnp.asarray(rng.normal(size=(b, t) + spec.latent_hw + (spec.tokenizer.latent_channels,)),
                                  jnp.float32),
           "actions": jnp.asarray(_actions(rng, b, t))}
  state = create_train_state(params, opt)
  key = jax.random.key(0)
  t0 = time.perf_counter()
  compiled = step.lower(state, batch, key).compile()
  compile_s = time.perf_counter() - t0
  try:
    xla_flops = float(compiled.cost_analysis()["flops"])
  except Exception:  # cost_analysis is best-effort per backend
    xla_flops = float("nan")
  holder = {"state": state}

  def one():
    holder["state"], m = compiled(holder["state"], batch, key)
    return m["loss"]

  sec = _time(one, steps)
  analytic = 3.0 * flops_per_clip(spec.dit) * b
  peak = peak_flops(jax.devices()[0])
  prof = {"profile": profiling.profile(compiled, one, profile_steps, profile_dir)} if profile_dir else {}
  return {**prof, "batch": b, "tokens_per_clip": spec.dit.tokens_per_frame * t, "cond_channels": spec.dit.cond_channels,
          "params_M": count_params(params) / 1e6,
          "step_ms": sec * 1e3, "steps_per_s": 1 / sec, "clips_per_s": b / sec, "compile_s": compile_s,
          "analytic_tflop_per_step": analytic / 1e12, "xla_tflop_per_step": xla_flops / 1e12,
          "achieved_tflops": analytic / sec / 1e12, "mfu": (analytic / sec / peak) if peak else None}


def bench_sample(size, reps=3, **kw) -> dict:
  s, spec, wm = build(size, **kw)
  b, p, horizon = s["sample_batch"], spec.context_frames, 2 * s["deviation_steps"]
  params = wm.init_params(jax.random.key(0))
  cam, he = _camera(spec.image_size[0]), np.eye(4, dtype=np.float32)
  rng = np.random.default_rng(1)
  ctx = jnp.asarray(rng.integers(0, 255, (b, p) + spec.image_size + (3,)), jnp.uint8)
  acts = jnp.asarray(_actions(rng, b, p + horizon))
  key = jax.random.key(0)
  t0 = time.perf_counter()
  jax.block_until_ready(wm.rollout(params, ctx, acts, cam, he, key, num_steps=s["sample_steps"]))
  first = time.perf_counter() - t0
  sec = _time(lambda: wm.rollout(params, ctx, acts, cam, he, key, num_steps=s["sample_steps"]), reps)
  return {"clips": b, "frames_per_clip": horizon, "image_size": spec.image_size[0], "sample_steps": s["sample_steps"],
          "seconds": sec, "frames_per_s": b * horizon / sec, "first_call_s": first}


def bench_sim(task: str, num_envs: int, steps: int, image: int, render: bool = True, substeps: int = 10,
              palm_contacts: bool = True, ls_iterations: int | None = None) -> dict:
  """Env-steps/s of `num_envs` envs for `steps` control steps (one jitted reset + the sim's one closed
  loop, sim/rollout.py, of one plan of `steps` steps, the scripted expert acting), timed on a second call.
  palm_contacts=False (push only): the scene without its 9 palm-particle pairs
  (tasks/push.drop_palm_contacts), to measure what they cost. ls_iterations: the solver's line-search
  cap instead of the scene's (Env's; not the same physics to the bit). The result counts the candidate
  contacts and constraint rows."""
  # lazy: mujoco/mjx, which the world_model command does without (module docstring)
  from wmdagger_jax.sim import env as sim_env
  from wmdagger_jax.sim import expert, rollout, tasks  # lazy: the same
  if expert.safe_batch(num_envs) < num_envs:  # before the tens of seconds of compiling
    raise ValueError(f"sim --envs {num_envs}: on the {jax.default_backend()} backend at most "
                     f"{expert.CPU_MAX_BATCH} envs a jitted call (sim.expert.CPU_MAX_BATCH: larger vmapped MJX "
                     "rollouts deadlocked XLA:CPU's thread pool, docs/simulation.md); pass a smaller --envs, or "
                     "measure on a GPU")
  env = sim_env.Env(tasks.get_task(task), image_size=(image, image), render=render, substeps=substeps,
                    max_episode_steps=10 ** 6, ls_iterations=ls_iterations)
  if not palm_contacts:
    from wmdagger_jax.sim.tasks import push  # lazy: the same
    push.drop_palm_contacts(env)
  init, act = expert.expert_controller(env, {"waypoint": 0.01, "timing": 0.1})

  def run(keys):
    s = jax.vmap(env.reset)(keys)

    def expert_act(s, c, _chunk, _j, _t):
      a, c = jax.vmap(act)(s, c)
      return a, c, {}

    s, c, _ = rollout.closed_loop(jax.vmap(env.step), s, jax.vmap(init)(keys, s), act=expert_act, num_plans=1,
                                  steps_per_plan=steps)
    img = s.obs["image"].astype(jnp.float32).mean() if render else 0.0
    return s.obs["pose"].sum() + img

  fn = jax.jit(run)
  t0 = time.perf_counter()
  jax.block_until_ready(fn(jax.random.split(jax.random.PRNGKey(0), num_envs)))
  first = time.perf_counter() - t0
  t0 = time.perf_counter()
  jax.block_until_ready(fn(jax.random.split(jax.random.PRNGKey(1), num_envs)))
  dt = time.perf_counter() - t0
  return {"task": task, "envs": num_envs, "steps": steps, "image": image if render else 0, "substeps": substeps,
          "env_steps_per_s": num_envs * steps / dt, "seconds": dt, "first_call_s": first,
          "palm_contacts": palm_contacts, "ls_iterations": int(env.mj_model.opt.ls_iterations),
          "contacts": int(env._data0._impl.ncon),
          "constraint_rows": int(env._data0._impl.efc_J.shape[0])}


def bench_policy(config_spec: str, batch: int = 256, calls: int = 200, episodes: int = 0) -> dict:
  """Chunk latency at batch 1 and chunks/s at `batch` of the config's policy (random weights, unit
  statistics); with episodes > 0 the evaluation harness's episodes/s (one compile excluded)."""
  from wmdagger_jax import configs as wm_configs  # lazy: ml_collections, which the world_model command does without
  cfg = wm_configs.load(config_spec)
  size = tuple(cfg.sim.image_size)
  spec = policy_training.model_spec(cfg.policy, size, cfg.data.rotation_repr)
  graphdef, params = nnx.split(policy_training.build_model(spec, 0))
  d = windows.action_dim(cfg.data.rotation_repr)
  unit = {"mean": [0.0] * d, "std": [1.0] * d}
  meta = {"model": spec.to_dict(), "execute_steps": cfg.policy.execute_steps, "action_mode": cfg.data.action_mode,
          "rotation_repr": cfg.data.rotation_repr, "flow_steps": cfg.policy.flow_steps,
          "stats": {"action": unit, "proprio": unit}}
  policy = policy_training.Policy(graphdef, params, meta)
  r = np.random.default_rng(0)
  pose = np.tile(np.array([[0.0, 0.0, 0.1, 0.0, 1.0, 0.0, 0.0]], np.float32), (batch, 1))
  img = r.integers(0, 256, (batch,) + size + (3,), dtype=np.uint8)
  one_img, one_pose = jnp.asarray(img[:1]), jnp.asarray(pose[:1])
  jax.block_until_ready(policy.jitted(one_img, one_pose))
  lat = []
  for _ in range(calls):
    t0 = time.perf_counter()
    jax.block_until_ready(policy.jitted(one_img, one_pose))
    lat.append(time.perf_counter() - t0)
  big_img, big_pose = jnp.asarray(img), jnp.asarray(pose)
  sec = _time(lambda: policy.jitted(big_img, big_pose), 20)
  out = {"image_size": list(size), "horizon": spec.horizon, "head": spec.head,
         "latency_ms_p50": 1e3 * float(np.median(lat)), "latency_ms_p99": 1e3 * float(np.percentile(lat, 99)),
         "batch": batch, "chunks_per_s": batch / sec}
  if episodes > 0:
    from wmdagger_jax.sim import env as sim_env  # lazy: mujoco/mjx, which the world_model command does without
    from wmdagger_jax.sim import evaluate as sim_evaluate  # lazy: the same
    env = sim_env.make_env(cfg.sim, render=True)
    kw = dict(num_episodes=episodes, seed=0, batch_size=min(cfg.eval.batch_size, episodes),
              execute_steps=cfg.policy.execute_steps)
    t0 = time.perf_counter()
    sim_evaluate.evaluate(policy, env, **kw)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    sim_evaluate.evaluate(policy, env, **dict(kw, seed=1))
    dt = time.perf_counter() - t0
    out.update(episodes=episodes, max_episode_steps=cfg.sim.max_episode_steps, episodes_per_s=episodes / dt,
               evaluate_first_call_s=first)
  return out


def bench_dinov2(batch: int = 256, dtype: str = "float32", steps: int = 10, image: int = 64,
                 attention_impl: str | None = "auto") -> dict:
  """Images/s of DINOv2 ViT-S/14 at 224 px (random weights) on uint8 frames of `image` px (resized
  inside, as the filter does), with the attention `attention_impl` (layers.attention_implementation:
  "auto" is cuDNN's on a GPU in bf16; None is JAX's own default)."""
  cfg = dinov2.Dinov2Config(dtype=dtype, attention_impl=attention_impl)
  graphdef, state = nnx.split(dinov2.Dinov2(cfg, rngs=nnx.Rngs(0)))
  frames = jnp.asarray(np.random.default_rng(0).integers(0, 256, (batch, image, image, 3), dtype=np.uint8))
  fn = jax.jit(dinov2.embed_fn, static_argnums=0)
  t0 = time.perf_counter()
  jax.block_until_ready(fn(graphdef, state, frames))
  first = time.perf_counter() - t0
  sec = _time(lambda: fn(graphdef, state, frames), steps)
  resolved = layers.attention_implementation(attention_impl, jnp.dtype(dtype), cfg.hidden_size // cfg.num_heads)
  return {"dtype": dtype, "attention_impl": attention_impl or "jax", "resolved": resolved or "jax", "batch": batch,
          "image": image, "images_per_s": batch / sec, "first_call_s": first}


COMMANDS = ("world_model", "synthesis", "sim", "policy", "dinov2")


def main(argv=None):
  argv = sys.argv[1:] if argv is None else list(argv)
  parallel.configure_xla()  # this entry point's one side effect, before JAX starts its backends
  if not argv or argv[0] in ("-h", "--help"):
    print(f"usage: python -m wmdagger_jax.bench {{{','.join(COMMANDS)}}} [flags]\n"
          f"  python -m wmdagger_jax.bench COMMAND --help lists a command's flags")
    return None
  if argv[0] not in COMMANDS:
    raise SystemExit(f"python -m wmdagger_jax.bench: unknown command {argv[0]!r}; expected one of {', '.join(COMMANDS)}")
  if argv[0] == "synthesis":  # its own flags (aggregation/benchmark.py)
    from wmdagger_jax.aggregation import benchmark  # lazy: ml_collections (the config), see the module docstring
    return benchmark.main(argv[1:])
  if argv[0] in ("sim", "policy", "dinov2"):
    return _main_other(argv)
  return _main_world_model(argv)


def add_sim_arguments(ap: argparse.ArgumentParser) -> None:
  """The sim command's flags (bench_sim's arguments), also those of bench/sim.py."""
  ap.add_argument("--task", default="push")
  ap.add_argument("--envs", type=int, nargs="+", default=[64])
  ap.add_argument("--steps", type=int, default=50)
  ap.add_argument("--image", type=int, default=64)
  ap.add_argument("--substeps", type=int, default=10)
  ap.add_argument("--no-render", action="store_true")
  ap.add_argument("--no-palm-contacts", action="store_true",
                  help="push: the scene without its palm-particle contact pairs (an A/B of what they cost)")
  ap.add_argument("--ls-iterations", type=int, default=None,
                  help="the MJX solver's line-search cap instead of the scene's (an A/B; not the same physics)")


def _main_other(argv):
  ap = argparse.ArgumentParser(prog="python -m wmdagger_jax.bench")
  ap.add_argument("what", choices=["sim", "policy", "dinov2"])
  add_sim_arguments(ap)
  ap.add_argument("--config", default="push:gpu")
  ap.add_argument("--batch", type=int, default=256)
  ap.add_argument("--episodes", type=int, default=0)
  ap.add_argument("--dtype", nargs="+", default=["float32", "bfloat16"])
  ap.add_argument("--attention-impl", type=_attention_impls, default=["auto"],
                  help="dinov2: comma-separated attention implementations, each timed per --dtype "
                       f"({', '.join(ATTENTION_IMPLS)}; 'jax' is JAX's own default)")
  a = ap.parse_args(argv)
  dev = jax.devices()[0]
  print(f"device: {dev.platform} {getattr(dev, 'device_kind', '')} x{jax.device_count()}, jax {jax.__version__}")
  if a.what == "sim":
    try:
      res = [bench_sim(a.task, n, a.steps, a.image, not a.no_render, a.substeps, not a.no_palm_contacts,
                       a.ls_iterations) for n in a.envs]
    except ValueError as e:  # a refused size or cap: one line, no traceback
      raise SystemExit(f"python -m wmdagger_jax.bench: {e}") from None
  elif a.what == "policy":
    res = [bench_policy(a.config, a.batch, episodes=a.episodes)]
  else:
    res = [bench_dinov2(a.batch, dt, attention_impl=_impl_arg(impl)) for dt in a.dtype for impl in a.attention_impl]
  for r in res:
    print(json.dumps({"what": a.what, "device": getattr(dev, "device_kind", dev.platform), **r}), flush=True)
  return res


ATTENTION_IMPLS = ("jax", "xla", "cudnn", "auto")


def _attention_impls(text: str) -> list[str]:
  names = [t.strip() for t in text.split(",") if t.strip()]
  bad = [n for n in names if n not in ATTENTION_IMPLS]
  if not names or bad:
    raise argparse.ArgumentTypeError(f"{text!r}: expected one or more of {', '.join(ATTENTION_IMPLS)}, comma-separated")
  return names


def _impl_arg(name: str):
  return None if name == "jax" else name  # DiTSpec.attention_impl: None is JAX's own default


def _compare_attention(a, overrides, device: str) -> dict:
  """Train steps of each --attention-impl variant, timed in turn for --rounds rounds in this process
  (each round compiles anew): the median step per variant and its ratio to the first variant's."""
  times = {name: [] for name in a.attention_impl}
  for r in range(a.rounds):
    for name in a.attention_impl:
      out = bench_train(a.size, steps=a.steps, image_size=a.image_size, attention_impl=_impl_arg(name),
                        attention=a.attention, overrides=overrides or None, reproject_condition=a.reproject_condition)
      times[name].append(out["step_ms"])
      print(f"round {r} {name}: step_ms {out['step_ms']:.1f}", flush=True)
  med = {name: float(np.median(v)) for name, v in times.items()}
  first = a.attention_impl[0]
  res = {"size": a.size, "device": device, "rounds": a.rounds, "step_ms": times, "median_step_ms": med,
         "ratio_to_" + first: {name: med[name] / med[first] for name in med}}
  print(json.dumps(res))
  return res


def _main_world_model(argv):
  ap = argparse.ArgumentParser(prog="python -m wmdagger_jax.bench")
  ap.add_argument("what", choices=["world_model"])
  ap.add_argument("--size", choices=list(SIZES), default="tiny")
  ap.add_argument("--image-size", type=int, default=None, help="override the image side (pixels)")
  ap.add_argument("--attention-impl", default="jax", type=_attention_impls, metavar="IMPL[,IMPL...]",
                  help=f"one of {', '.join(ATTENTION_IMPLS)} (jax: jax.nn.dot_product_attention's default; xla: "
                  "models/layers.xla_attention, the pipeline's off cuDNN; auto: the pipeline's choice), or "
                  "several, comma-separated: each timed in turn for --rounds rounds, with ratios to the first")
  ap.add_argument("--rounds", type=int, default=1, help="rounds over the --attention-impl variants (train only)")
  ap.add_argument("--attention", default="full", choices=["full", "factorized"])
  ap.add_argument("--steps", type=int, default=20)
  ap.add_argument("--skip-sample", action="store_true")
  ap.add_argument("--profile", default=None, metavar="DIR",
                  help="also trace --profile-steps train steps into DIR and print where their time goes, per HLO "
                  "kind (attention, matmul, reduction, elementwise, layout) and per instruction (profiling.py)")
  ap.add_argument("--profile-steps", type=int, default=5)
  ap.add_argument("--set", action="append", default=[], metavar="KEY=INT",
                  help="override a size key, e.g. --set batch_size=128 --set hidden_size=768 (repeatable)")
  ap.add_argument("--reproject-condition", action="store_true",
                  help="the world model conditioned on its reprojected context (world_model.reproject_condition)")
  a = ap.parse_args(argv)
  overrides = {}
  for kv in a.set:
    k, _, v = kv.partition("=")
    try:
      overrides[k] = float(v) if k == "mlp_ratio" else int(v)
    except ValueError:
      raise SystemExit(f"--set {kv!r}: expected KEY=INTEGER") from None
  if a.profile and not profiling.expose_kernels():
    print("warning: JAX's backends started before --profile could turn XLA's command buffers off; a GPU trace "
          f"may show them as 'opaque' events (set XLA_FLAGS={profiling.KERNELS_FLAG} yourself)", file=sys.stderr)
  dev = jax.devices()[0]
  print(f"device: {dev.platform} {getattr(dev, 'device_kind', '')} x{jax.device_count()}, jax {jax.__version__}")
  device = getattr(dev, "device_kind", dev.platform)
  if len(a.attention_impl) > 1:
    return _compare_attention(a, overrides, device)
  kw = dict(image_size=a.image_size, attention_impl=_impl_arg(a.attention_impl[0]), attention=a.attention,
            overrides=overrides or None, reproject_condition=a.reproject_condition)
  res = {"size": a.size, "device": device, **{k: v for k, v in kw.items() if v}}
  res["train"] = bench_train(a.size, steps=a.steps, profile_dir=a.profile, profile_steps=a.profile_steps, **kw)
  prof = res["train"].pop("profile", None)
  print("train:", json.dumps(res["train"]))
  if prof:
    print("profile:", json.dumps(prof))
  if not a.skip_sample:
    res["sample"] = bench_sample(a.size, **kw)
    print("sample:", json.dumps(res["sample"]))
  print(json.dumps(res))
  return res


if __name__ == "__main__":
  main()
