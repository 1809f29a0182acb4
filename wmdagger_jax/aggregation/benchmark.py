"""Timing of synthesis + filtering for a config (the issue's goal: 1500 clips of the gpu config in under a
minute on one H100). Weights do not change the compute, so the world model and DINOv2 ViT-S/14 are
randomly initialised and the demos are random-walk poses with noise images of the config's size.

  python -m wmdagger_jax.aggregation.benchmark --config push:gpu --num_clips 1500 [--replay] [--reproject]
                                                [--out t.json]

Prints (and writes) JSON: seconds for planning, world-model rollout (first batch = compile, then the
rest), and embedding + filtering with each encoder (dinov2 ViT-S at 224 px, tokenizer, pixels). With
--replay also the synthesize stage's simulator replay of the clips' 2k actions (the ground truth,
rollout.make_replay on the config's MJX scene from freshly reset states): its first batch (the
compilation) and the rest, so that the stage's two parts can be compared. With --reproject also the
filter stage's reprojection of the pivot frames to the clips' poses (aggregation/reproject.py, through
the plane z = 0 below the random-walk cameras): inpainted and with the world model's frames in the holes
in one pass (the filter stage's call), and the filled frames alone (a composite method's call).
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from wmdagger_jax import configs as wm_configs
from wmdagger_jax import geometry, workdir
from wmdagger_jax.aggregation import corrective, filtering, rollout
from wmdagger_jax.models import dinov2
from wmdagger_jax.models import tokenizer as tok
from wmdagger_jax.models import world_model as wm_lib


def fake_demos(config, num: int = 20, steps: int = 120, seed: int = 0) -> list[dict]:
  rng = np.random.default_rng(seed)
  h, w = config.sim.image_size
  eps = []
  for _ in range(num):
    pos = np.cumsum(rng.normal(0, 0.005, (steps + 1, 3)), 0).astype(np.float32) + [0, 0, 0.3]
    q = np.tile(np.array([0, 1, 0, 0], np.float32), (steps + 1, 1))
    eps.append({"image": rng.integers(0, 256, (steps, h, w, 3), dtype=np.uint8),
                "pose": np.concatenate([pos[:-1], q[:-1]], 1), "gripper": np.ones(steps, np.float32),
                "action": np.concatenate([pos[1:], q[1:], np.ones((steps, 1), np.float32)], 1)})
  return eps


def time_replay(config, actions) -> dict:
  """Seconds of the simulator replay of `actions` [n, 2k, 8] (the plan's, shifted onto each reset
  state's TCP so that the arm moves by the plan's steps): the first batch (compile included), then all n."""
  from wmdagger_jax.sim import env as sim_env  # lazy: mujoco / mjx, which the rest of this benchmark does without
  from wmdagger_jax.sim import expert as sim_expert  # lazy: the same
  env = sim_env.make_env(config.sim, render=True)
  batch = sim_expert.safe_batch(config.synthesis.batch_size)
  replay = rollout.make_replay(env, batch)
  n = len(actions)
  def reset(key):
    s = env.reset(key)
    return env.sim_state(s), s.obs["pose"]

  states, tcp = jax.device_get(jax.jit(jax.vmap(reset))(jax.random.split(jax.random.key(4), n)))
  states, tcp = {k: np.asarray(v) for k, v in states.items()}, np.asarray(tcp)
  acts = np.array(actions, np.float32)
  acts[..., :3] += tcp[:, None, :3] - acts[:, :1, :3]  # the plan's moves, from where each arm is
  t0 = time.time()
  replay({k: v[:batch] for k, v in states.items()}, acts[:batch])
  first = time.time() - t0
  t0 = time.time()
  replay(states, acts)
  sec = time.time() - t0
  return {"replay_batch": batch, "replay_first_batch_incl_compile_s": round(first, 2), "replay_s": round(sec, 2),
          "replay_clips_per_s": round(n / sec, 1)}


def time_reproject(demos, plan, frames, camera, hand_eye) -> dict:
  """Seconds of `reproject.reprojected_pivots` for the plan's clips (demos: fake_demos' episodes, given the
  camera and hand-eye transform here): with fills=(None, frames), the inpainted and the composited frames in
  one pass, and with fills=(frames,), each after a compiling call on two clips; frames/s of each."""
  from wmdagger_jax.aggregation import reproject  # lazy: OpenCV
  demos = [{**d, "camera": geometry.camera_to_dict(camera), "hand_eye": np.asarray(hand_eye, np.float32)}
           for d in demos]
  out, n_frames = {}, int(np.prod(frames.shape[:2]))
  for name, fills in (("reproject_inpainted_and_filled", (None, frames)), ("reproject_filled", (frames,))):
    two = tuple(None if f is None else f[:2] for f in fills)
    reproject.reprojected_pivots(demos, plan.take(np.arange(2)), fills=two)  # compiles
    t0 = time.time()
    reproject.reprojected_pivots(demos, plan, fills=fills)
    sec = time.time() - t0
    out[f"{name}_s"], out[f"{name}_frames_per_s"] = round(sec, 2), round(n_frames / sec, 1)
  return out


def _block(x):
  return jax.block_until_ready(x)


def main(argv=None) -> dict:
  ap = argparse.ArgumentParser()
  ap.add_argument("--config", default="push:gpu")
  ap.add_argument("--num_clips", type=int, default=1500)
  ap.add_argument("--replay", action="store_true", help="also time the simulator replay (needs mujoco / mjx)")
  ap.add_argument("--reproject", action="store_true", help="also time the filter stage's reprojection of I_m")
  ap.add_argument("--out", default="")
  args = ap.parse_args(argv)
  config = wm_configs.load(args.config)
  s, p = config.synthesis, config.data.context_frames
  h, w = config.sim.image_size
  res = {"device": str(jax.devices()[0].device_kind), "num_devices": jax.device_count(), "num_clips": args.num_clips,
         "image_size": [h, w], "deviation_steps": s.deviation_steps, "batch_size": s.batch_size,
         "wm_sample_steps": config.world_model.sample_steps, "wm_hidden": config.world_model.hidden_size,
         "wm_depth": config.world_model.depth, "future_frames": config.data.future_frames}
  demos = fake_demos(config)
  t0 = time.time()
  plan = corrective.synthesize_plan(jax.random.key(0), demos, args.num_clips, s.deviation_steps,
                                    min_angle_deg=s.min_angle_deg, context=p, horizon=s.continuation_steps)
  res["plan_s"] = round(time.time() - t0, 3)

  spec = wm_lib.WorldModelSpec.from_config(config, image_size=(h, w))
  wm = wm_lib.WorldModel(spec, tok.LatentStats.identity(spec.tokenizer.latent_channels), np.ones(7))
  params = jax.jit(wm.init_params)(jax.random.key(1))
  K = np.array([[w, 0, w / 2], [0, w, h / 2], [0, 0, 1]], np.float32)
  camera = geometry.pinhole(K, h, w)
  roll = rollout.BatchedRollout(wm, params, camera, np.eye(4, dtype=np.float32),
                                batch_size=s.batch_size, num_steps=config.world_model.sample_steps,
                                sampler=config.world_model.sampler)
  ctx = rollout.context_frames(demos, plan.episode, plan.pivot, p)
  acts = rollout.rollout_actions(demos, plan.episode, plan.pivot, plan.actions, p, spec.condition_source)
  t0 = time.time()
  roll(ctx[:s.batch_size], acts[:s.batch_size], jax.random.key(2))
  res["wm_first_batch_incl_compile_s"] = round(time.time() - t0, 2)
  t0 = time.time()
  frames = roll(ctx, acts, jax.random.key(3))
  res["wm_rollout_s"] = round(time.time() - t0, 2)
  res["wm_clips_per_s"] = round(args.num_clips / res["wm_rollout_s"], 1)

  terminal, real = frames[:, -1], rollout.real_frames(demos, plan.episode, plan.pivot)
  make = lambda: dinov2.Dinov2(dinov2.Dinov2Config(), rngs=nnx.Rngs(0))  # noqa: E731
  gdef = nnx.graphdef(nnx.eval_shape(make))
  dstate = jax.jit(lambda: nnx.state(make()))()
  dfn = jax.jit(dinov2.embed_fn, static_argnums=0)
  encoders = {"dinov2": filtering.Encoder("dinov2", lambda x: dfn(gdef, dstate, jnp.asarray(x))),
              "tokenizer": filtering.tokenizer_encoder(wm, params["tokenizer"]),
              "pixels": filtering.pixels_encoder()}
  for name, enc in encoders.items():
    filtering.similarities(enc, terminal[:config.filter.batch_size], real[:config.filter.batch_size],
                           config.filter.batch_size)  # compile
    t0 = time.time()
    sim = filtering.similarities(enc, terminal, real, config.filter.batch_size)
    keep, _ = filtering.filter_clips(sim, "mean")
    res[f"filter_{name}_s"] = round(time.time() - t0, 2)
  res["total_synthesis_plus_dinov2_filter_s"] = round(res["plan_s"] + res["wm_rollout_s"] + res["filter_dinov2_s"], 2)
  if args.replay:
    res.update(time_replay(config, plan.actions))
  if args.reproject:
    res.update(time_reproject(demos, plan, frames, camera, np.eye(4, dtype=np.float32)))
  print(json.dumps(res))  # one line, as every `python -m wmdagger_jax.bench` figure
  if args.out:
    workdir.write_json(args.out, res)
  return res


if __name__ == "__main__":
  main()
