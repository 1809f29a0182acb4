"""Does the world model learn the action condition? (issue 5, "it learns the condition")

Trains the tokenizer and the world model (the real stage functions) on synthetic eye-in-hand videos
(tests/helpers/synthetic_plane.py: a camera moved by a random walk over a textured plane, ray-cast exactly),
then predicts q frames for held-out episodes (other random walks) from p context frames with
  true     the recorded actions,
  shuffled the actions of another held-out window (another motion),
  zero     every action = the anchor (no motion),
and reports PSNR / SSIM against the ground truth. A model that uses the condition must score clearly
higher with the true actions.

  python tests/helpers/wm_condition_experiment.py --injection concat --wm-steps 1500 --out /tmp/wmcond
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import synthetic_plane as sp  # noqa: E402


def make_config(size=32, tok_steps=400, wm_steps=1500, injection="concat", batch=16, hidden=128, depth=4,
                tok_lr=1e-3, wm_lr=8e-4, condition_source="pose", cond_dropout=0.0):
  from wmdagger_jax import config as wm_config
  c = wm_config.base_config(variant="tiny")
  c.sim.image_size = (size, size)
  c.data.update(context_frames=2, future_frames=4)
  c.tokenizer.update(steps=tok_steps, batch_size=32, warmup_steps=min(50, tok_steps // 4), checkpoint_every=10**6,
                     learning_rate=tok_lr)
  c.world_model.update(steps=wm_steps, batch_size=batch, warmup_steps=min(100, wm_steps // 4), hidden_size=hidden,
                       depth=depth, num_heads=4, cond_injection=injection, checkpoint_every=10**6, condition_source=condition_source,
                       sample_every=10**6, ema_decay=0.995, learning_rate=wm_lr, sample_steps=8,
                       cond_dropout=cond_dropout)
  c.run.progress = False
  c.run.log_every = 100
  wm_config.validate_config(c)
  return c


def flow_loss_gap(wm, params, win, rows, camera, hand_eye, lams=(0.3, 0.6, 0.9), seeds=3) -> dict:
  """Held-out rectified-flow loss at fixed noise levels with true / shuffled / zero actions (the
  library's training.world_model.flow_loss_gap, all three variants), rounded to 4 decimals."""
  from wmdagger_jax.training import world_model as wm_training
  gap = wm_training.flow_loss_gap(wm, params, win, rows, camera, hand_eye, lams=lams, seeds=seeds,
                                  variants=wm_training.FLOW_GAP_VARIANTS)
  return {k: round(v, 4) for k, v in gap.items()}


def run(out, *, injection="concat", tok_steps=400, wm_steps=1500, train_episodes=24, steps_per_episode=48,
        test_episodes=8, size=32, tokenizer_dir=None, speed=0.03, tiles=4, condition_source="pose", cond_dropout=0.0,
        guidance=(1.0,), log=print):
  import jax
  from wmdagger_jax.training.tokenizer import encode_frames, load_tokenizer, train_tokenizer
  from wmdagger_jax.training.world_model import build_windows, evaluate_condition, load_world_model, train_world_model
  out = pathlib.Path(out)
  c = make_config(size, tok_steps, wm_steps, injection, condition_source=condition_source, cond_dropout=cond_dropout)
  t0 = time.time()
  train = sp.make_episodes(train_episodes, steps_per_episode, size, seed=1, speed=speed, tiles=tiles)
  test = sp.make_episodes(test_episodes, steps_per_episode, size, seed=2, speed=speed, tiles=tiles)
  def logger(stage):
    return lambda step, m: log(f"[{stage}] {step}: " + ", ".join(f"{k}={v:.4g}" for k, v in m.items()))
  tok_dir = pathlib.Path(tokenizer_dir) if tokenizer_dir else out / "tokenizer"
  tok_summary = None
  if not (tok_dir / "tokenizer.json").exists():
    frames = np.concatenate([e["image"] for e in train])
    tok_summary = train_tokenizer(c, frames, tok_dir, log=logger("tokenizer"))
    log(f"tokenizer: {tok_summary} ({time.time() - t0:.0f}s)")
  t1 = time.time()
  tag = f"{injection}_{condition_source}" + (f"_drop{cond_dropout:g}" if cond_dropout else "")
  wm_dir = out / f"wm_{tag}"
  if (wm_dir / "world_model.json").exists():  # trained before: evaluate only
    summary = json.loads((wm_dir / "world_model.json").read_text())["summary"]
  else:
    summary = train_world_model(c, train, tok_dir, wm_dir, log=logger("world_model"))
  t2 = time.time()
  wm, params, camera, hand_eye = load_world_model(wm_dir, tok_dir)
  vae, stats = load_tokenizer(tok_dir)
  frames = np.concatenate([e["image"] for e in test])
  win = build_windows(test, np.asarray(stats.normalize(encode_frames(vae, frames))), 2, 4, condition_source)
  rows = np.arange(0, len(win.grid), 3)
  res = {}
  for w in guidance:  # classifier-free guidance on the ray map (needs cond_dropout > 0 unless w = 1)
    suffix = "" if w == 1.0 else f"_g{w:g}"
    r = evaluate_condition(wm, params, win, rows, camera, hand_eye, jax.random.key(0), num_steps=8, sampler="euler",
                           guidance=w)
    res.update({f"{k}{suffix}": v for k, v in r.items() if not suffix or not k.endswith(("copy_last", "recon"))})
  # 1 Euler step from pure noise = z1 - v(z1, 1): the model's mean (MMSE) prediction of the frames.
  res1 = evaluate_condition(wm, params, win, rows, camera, hand_eye, jax.random.key(0), num_steps=1, sampler="euler")
  res.update({f"{k}_1step": v for k, v in res1.items() if not k.endswith(("copy_last", "recon"))})
  res.update(flow_loss_gap(wm, params, win, rows[:64], camera, hand_eye))
  result = {"injection": injection, "condition_source": condition_source, "cond_dropout": cond_dropout,
            "guidance": list(guidance), "held_out_windows": int(len(rows)), **{k: round(v, 3) for k, v in res.items()},
            "train_summary": summary, "tokenizer": tok_summary, "wm_train_seconds": round(t2 - t1, 1),
            "wm_steps": wm_steps, "tok_steps": tok_steps, "image_size": size, "speed_m_per_step": speed,
            "tiles_per_m": tiles}
  log(json.dumps(result))
  (out / f"result_{tag}.json").write_text(json.dumps(result, indent=2))
  return result


if __name__ == "__main__":
  ap = argparse.ArgumentParser()
  ap.add_argument("--out", default="/tmp/wm_condition")
  ap.add_argument("--injection", default="concat")
  ap.add_argument("--tok-steps", type=int, default=400)
  ap.add_argument("--wm-steps", type=int, default=1500)
  ap.add_argument("--train-episodes", type=int, default=24)
  ap.add_argument("--tokenizer-dir", default=None)
  ap.add_argument("--speed", type=float, default=0.03)
  ap.add_argument("--tiles", type=int, default=4)
  ap.add_argument("--condition-source", default="pose", help="comma list of pose,action")
  ap.add_argument("--cond-dropout", type=float, default=0.0, help="world_model.cond_dropout (guidance needs > 0)")
  ap.add_argument("--guidance", default="1", help="comma list of classifier-free guidance weights to sample with")
  a = ap.parse_args()
  for src in a.condition_source.split(","):
    for inj in a.injection.split(","):
      run(a.out, injection=inj, tok_steps=a.tok_steps, wm_steps=a.wm_steps, train_episodes=a.train_episodes,
          tokenizer_dir=a.tokenizer_dir or (pathlib.Path(a.out) / "tokenizer"), speed=a.speed, tiles=a.tiles,
          condition_source=src, cond_dropout=a.cond_dropout,
          guidance=tuple(float(w) for w in a.guidance.split(",")))
