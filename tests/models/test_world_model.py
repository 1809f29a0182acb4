"""World model (models/world_model.py, dit.py): tokens, ray-map conditions, FLOP count, predict/rollout
consistency, classifier-free guidance, attention choice, metrics."""

import dataclasses
import functools

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

import synthetic_plane as sp  # tests/helpers/ (tests/conftest.py puts it on the path)
from wm_cases import make_actions, make_spec, make_tiny_wm

from wmdagger_jax import geometry
from wmdagger_jax.models.dit import VideoDiT, flops_per_clip, patchify, unpatchify
from wmdagger_jax.models.tokenizer import LatentStats
from wmdagger_jax.models.world_model import (WorldModel, conditions, flow_training_loss, reprojected_context, ssim,
                                             window_psnr_ssim)


def test_patchify_roundtrip_and_layout():
  x = np.random.default_rng(0).normal(size=(2, 3, 8, 6, 5)).astype(np.float32)
  t = np.asarray(patchify(x, 2))
  assert t.shape == (2, 3, 12, 20)
  # token (row 1, col 2) of frame 1 = pixels [2:4, 4:6], flattened (dy, dx, c)
  np.testing.assert_array_equal(t[0, 1, 1 * 3 + 2], x[0, 1, 2:4, 4:6].reshape(-1))
  np.testing.assert_array_equal(np.asarray(unpatchify(jnp.asarray(t), 2, 8, 6)), x)


def test_conditions_are_action2image_per_clip():
  spec = make_spec(p=2, q=3, size=32)
  cam, he = sp.make_camera(32), np.eye(4, dtype=np.float32)
  acts = make_actions(3, 5)
  got = np.asarray(jax.jit(lambda a: conditions(spec, a, cam, he))(acts))
  for b in range(3):
    ref = np.asarray(geometry.action2image(acts[b, 1], acts[b], cam, he, height=8, width=8))
    np.testing.assert_allclose(got[b][..., :3], ref[..., :3], atol=1e-4)
    np.testing.assert_allclose(got[b][..., 6:], ref[..., 6:], atol=1e-4)
    # ΔD is the ray shift d_{t+i} - d_t over its length: the shift's float32 rounding (rays of length 1,
    # a few 1e-8) divided by that length, which is 1e-4 rad and less at some pixels here, so its error
    # bound grows as 1 / |shift| (jit and eager round differently, and by the host's vector width)
    raw = np.asarray(geometry.action2image(acts[b, 1], acts[b], cam, he, height=8, width=8, shift="raw"))
    length = np.linalg.norm(raw[..., 3:6], axis=-1, keepdims=True)
    assert (np.abs(got[b][..., 3:6] - ref[..., 3:6]) <= 1e-4 + 5e-7 / np.maximum(length, 1e-12)).all()
  np.testing.assert_allclose(got[:, 1, ..., :6], 0.0, atol=1e-6)  # the anchor frame has no motion


@pytest.mark.parametrize("attention,injection", [("full", "concat"), ("factorized", "both")])
def test_flop_count_matches_xla(attention, injection):
  spec = make_spec(p=2, q=2, size=32, injection=injection, attention=attention).dit
  graphdef, params = nnx.split(VideoDiT(spec, rngs=nnx.Rngs(0)))
  fwd = lambda p, z, c, lam: nnx.merge(graphdef, p)(z, c, lam)
  z = jax.ShapeDtypeStruct((1, 4, 8, 8, 4), jnp.float32)
  c = jax.ShapeDtypeStruct((1, 4, 8, 8, 7), jnp.float32)
  lam = jax.ShapeDtypeStruct((1, 4), jnp.float32)
  xla = jax.jit(fwd).lower(params, z, c, lam).compile().cost_analysis()["flops"]
  np.testing.assert_allclose(flops_per_clip(spec), xla, rtol=0.15)


@pytest.fixture(scope="module")
def tiny_wm():
  return make_tiny_wm()


def test_predict_and_rollout_consistent(tiny_wm):
  wm, params = tiny_wm
  cam, he = sp.make_camera(16), np.eye(4, dtype=np.float32)
  ctx = np.random.default_rng(0).integers(0, 256, (2, 1, 16, 16, 3)).astype(np.uint8)
  acts = make_actions(2, 6)
  key = jax.random.key(5)
  one = np.asarray(wm.predict(params, ctx, acts[:, :3], cam, he, jax.random.fold_in(key, 0), num_steps=2))
  assert one.shape == (2, 2, 16, 16, 3) and one.dtype == np.uint8
  roll = np.asarray(wm.rollout(params, ctx, acts[:, :3], cam, he, key, num_steps=2))
  np.testing.assert_array_equal(roll, one)  # one chunk of rollout == predict
  long = np.asarray(wm.rollout(params, ctx, acts[:, :6], cam, he, key, num_steps=2))  # L = 5: chunks 2 + 2 + 1
  assert long.shape == (2, 5, 16, 16, 3)
  np.testing.assert_array_equal(long[:, :2], one)  # later chunks don't change earlier frames
  other = np.asarray(wm.predict(params, ctx, make_actions(2, 3, seed=9), cam, he, jax.random.fold_in(key, 0), num_steps=2))
  assert np.abs(other.astype(int) - one).mean() > 0  # the actions reach the output
  with pytest.raises(ValueError, match="context_frames"):
    wm.predict(params, ctx[:, :, :8], acts[:, :3], cam, he, key)
  with pytest.raises(ValueError, match="exactly"):
    wm.predict(params, ctx, acts[:, :4], cam, he, key)


class _GeometricOracle(WorldModel):
  """A stand-in world model whose 'frames' carry the camera's x position: a frame is filled with
  100 + x (mm, world frame); encode / decode map it to and from a latent filled with the same number,
  and the sampler predicts each target frame as the last context frame's x plus the condition's ΔO_x
  (so a frame is right iff its ray map is anchored at the frame before it and placed at its own pose)."""

  def encode(self, vae_params, frames_u8, chunk=512):
    c, (h, w) = self.spec.tokenizer.latent_channels, self.spec.latent_hw
    v = jnp.asarray(frames_u8, jnp.float32).mean(axis=(-3, -2, -1))
    return jnp.broadcast_to(v[..., None, None, None], v.shape + (h, w, c))

  def decode(self, vae_params, latents, chunk=512):
    hh, ww = self.spec.image_size
    v = jnp.round(latents[..., 0, 0, 0]).astype(jnp.uint8)
    return jnp.broadcast_to(v[..., None, None, None], v.shape + (hh, ww, 3))

  def sample_latents(self, dit_params, context_latents, cond, rng, num_steps, sampler, guidance=1.0):
    p = self.spec.context_frames
    dx_mm = 1000.0 * cond[:, p:, 0, 0, 0] * self.cond_scale[0]  # [B, q]
    return jnp.broadcast_to((context_latents[:, -1, 0, 0, 0][:, None] + dx_mm)[..., None, None, None],
                            dx_mm.shape + context_latents.shape[2:])


def test_one_call_generation_equals_the_chained_rollout_in_shape_and_alignment():
  """2k frames in one call (q = 2k, the paper's Î_{1:2k} = f(I_{m-p:m}, a'_{1:2k})) or chained (q < 2k,
  each chunk anchored at the last frame of the chunk before): frame j sits at a'_j either way."""
  from wmdagger_jax.aggregation import corrective
  p, k, size = 2, 3, 16
  pivot = np.array([0.04, 0.0, 0.3, 0, 1, 0, 0, 1], np.float32)  # camera looking down, x = 40 mm
  plan = np.asarray(corrective.recovery_actions(pivot, np.array([1.0, 0, 0], np.float32), 0.005, k))  # 5 mm steps
  ctx_vec = np.stack([pivot + np.array([-0.005, 0, 0, 0, 0, 0, 0, 0], np.float32), pivot])
  actions = np.concatenate([ctx_vec, plan])[None]  # [1, p + 2k, 8]
  ctx = np.stack([np.full((size, size, 3), 100 + round(1000 * a[0]), np.uint8) for a in ctx_vec])[None]
  expected = 100 + np.round(1000 * plan[:, 0])  # 145, 150, 155, 150, 145, 140
  outs = {}
  for q in (2 * k, k, 2):  # one call; two chunks; three chunks
    spec = dataclasses.replace(make_spec(p=p, q=q, size=size), condition_frame="world")
    wm = _GeometricOracle(spec, LatentStats.identity(4), np.full(7, 0.01, np.float32))
    outs[q] = np.asarray(wm.rollout({"tokenizer": None, "dit": None}, ctx, actions, sp.make_camera(size),
                                    np.eye(4, dtype=np.float32), jax.random.key(0), num_steps=1))
    assert outs[q].shape == (1, 2 * k, size, size, 3)
    np.testing.assert_array_equal(outs[q][0, :, 0, 0, 0], expected)
  np.testing.assert_array_equal(outs[2 * k], outs[k])


def test_classifier_free_guidance_on_the_ray_map():
  """null_condition: with drop = 1 the DiT ignores the ray map; guided sampling takes
  v_null + w (v_cond - v_null) at every Euler step (a brute-force Euler loop with two DiT calls a step),
  and w = 1 is plain conditional sampling (the same loop with the conditional velocity alone)."""
  from wmdagger_jax import flow
  base = make_spec(p=1, q=2, size=16)
  spec = dataclasses.replace(base, dit=dataclasses.replace(base.dit, depth=1, null_condition=True))
  wm = WorldModel(spec, LatentStats.identity(4), np.full(7, 0.5, np.float32))
  params = {"dit": nnx.state(VideoDiT(spec.dit, rngs=nnx.Rngs(0)), nnx.Param)}  # the DiT alone: no VAE to compile
  perturb = jax.jit(lambda t: jax.tree.map(lambda x: x + 0.05 * jax.random.normal(jax.random.key(x.size), x.shape), t))
  params["dit"] = perturb(params["dit"])
  dit = wm.dit(params["dit"])
  r = np.random.default_rng(0)
  ctx = jnp.asarray(r.normal(size=(2, 1, 4, 4, 4)), jnp.float32)
  conds = jax.jit(lambda a: wm.scaled_conditions(a, sp.make_camera(16), jnp.eye(4)))
  cond, other = conds(jnp.asarray(make_actions(2, 3))), conds(jnp.asarray(make_actions(2, 3, seed=5)))
  z = jnp.asarray(r.normal(size=(2, 3, 4, 4, 4)), jnp.float32)
  lam = jnp.asarray([[0.0, 0.7, 0.7]] * 2)
  ones = jnp.ones((2,))
  run = jax.jit(lambda x, c, lf, d: dit(x, c, lf, d))  # one compile, not op by op
  np.testing.assert_allclose(np.asarray(run(z, cond, lam, ones)), np.asarray(run(z, other, lam, ones)), atol=1e-6)
  assert np.abs(np.asarray(run(z, cond, lam, ones * 0)) - np.asarray(run(z, other, lam, ones * 0))).max() > 1e-4
  key, n = jax.random.key(3), 3
  grid = np.asarray(flow.timestep_grid(n))

  def brute(w):
    zt = jax.random.normal(key, (2, 2, 4, 4, 4), jnp.float32)
    for a, b in zip(grid[:-1], grid[1:]):  # lambda from 1 down to 0
      lf = jnp.concatenate([jnp.zeros((2, 1)), jnp.full((2, 2), a)], axis=1)
      x = jnp.concatenate([ctx, zt], axis=1)
      v_c = run(x, cond, lf, ones * 0)[:, 1:]
      v = v_c if w == 1.0 else run(x, cond, lf, ones)[:, 1:] + w * (v_c - run(x, cond, lf, ones)[:, 1:])
      zt = zt + (b - a) * v
    return np.asarray(zt)

  for w in (2.5, 1.0):
    got = jax.jit(lambda: wm.sample_latents(params["dit"], ctx, cond, key, n, "euler", guidance=w))()
    np.testing.assert_allclose(np.asarray(got), brute(w), atol=2e-4)
  with pytest.raises(ValueError, match="cond_dropout"):
    plain = WorldModel(base, LatentStats.identity(4), np.full(7, 0.5, np.float32))
    plain.sample_latents(params["dit"], ctx, cond, key, n, "euler", guidance=2.0)


def test_auto_attention_is_xla_off_gpu_and_probes_outside_the_trace():
  """attention_impl="auto" (the config default) picks cuDNN only on a GPU where a probe runs: here (CPU)
  the DiT's output equals XLA's bit for bit, and the probe, called while a program is traced, is
  evaluated at once (a failure is caught there, not staged into the traced program)."""
  from wmdagger_jax.models import layers
  spec_x = make_spec(p=1, q=2, size=16).dit
  spec_a = dataclasses.replace(spec_x, attention_impl="auto")
  spec_x = dataclasses.replace(spec_x, attention_impl="xla")
  r = np.random.default_rng(1)
  z, cond = jnp.asarray(r.normal(size=(2, 3, 4, 4, 4)), jnp.float32), jnp.asarray(r.normal(size=(2, 3, 4, 4, 7)), jnp.float32)
  lam = jnp.asarray([[0.0, 0.3, 0.3]] * 2)
  graphdef_a, params = nnx.split(VideoDiT(spec_a, rngs=nnx.Rngs(0)))
  graphdef_x, _ = nnx.split(VideoDiT(spec_x, rngs=nnx.Rngs(0)))
  params = jax.tree.map(lambda x: x + 0.05 * jax.random.normal(jax.random.key(x.size), x.shape), params)
  run = lambda g: np.asarray(jax.jit(lambda p: nnx.merge(g, p)(z, cond, lam))(params))
  np.testing.assert_array_equal(run(graphdef_a), run(graphdef_x))
  assert layers.attention_implementation("cudnn", jnp.bfloat16) == "xla"  # a GPU-saved choice, loaded on CPU
  layers._CUDNN_OK.clear()
  probed = jax.jit(lambda x: x + float(layers._cudnn_works(64, jnp.bfloat16)))(jnp.zeros(()))
  assert float(probed) == 0.0 and layers._CUDNN_OK == {(64, "bfloat16"): False}  # no cuDNN on a CPU


def test_chunked_map_equals_plain_call():
  from wmdagger_jax.models.world_model import _chunked
  x = jnp.arange(46.0).reshape(23, 2)
  for chunk in (5, 23, 50):
    np.testing.assert_array_equal(np.asarray(_chunked(lambda a: a * 2 + 1, x, chunk)), np.asarray(x * 2 + 1))


def _ssim_bruteforce(x, y, win=11, sigma=1.5):
  g = np.exp(-0.5 * ((np.arange(win) - (win - 1) / 2) / sigma) ** 2)
  w = np.outer(g, g) / np.outer(g, g).sum()
  c1, c2 = 0.01 ** 2, 0.03 ** 2
  vals = []
  for i in range(x.shape[0] - win + 1):
    for j in range(x.shape[1] - win + 1):
      a, b = x[i:i + win, j:j + win], y[i:i + win, j:j + win]
      ma, mb = (w * a).sum(), (w * b).sum()
      va, vb, cov = (w * (a - ma) ** 2).sum(), (w * (b - mb) ** 2).sum(), (w * (a - ma) * (b - mb)).sum()
      vals.append((2 * ma * mb + c1) * (2 * cov + c2) / ((ma ** 2 + mb ** 2 + c1) * (va + vb + c2)))
  return np.mean(vals)


def test_psnr_ssim_against_bruteforce():
  r = np.random.default_rng(0)
  a = r.integers(0, 256, (1, 20, 18, 3)).astype(np.uint8)
  b = np.clip(a + r.normal(0, 20, a.shape), 0, 255).astype(np.uint8)
  psnr, s = window_psnr_ssim(b, a)
  mse = np.mean((a / 255.0 - b / 255.0) ** 2)
  np.testing.assert_allclose(psnr, 10 * np.log10(1 / mse), rtol=1e-5)
  luma = lambda u: (u[0] / 255.0) @ np.array([0.299, 0.587, 0.114])
  np.testing.assert_allclose(s, _ssim_bruteforce(luma(b), luma(a)), rtol=1e-4)
  assert float(ssim(a / 255.0, a / 255.0)) == pytest.approx(1.0, abs=1e-6)
  # a batch with leading axes [2, 3]: the mean over its images' windows (all of one size)
  xs = r.integers(0, 256, (2, 3, 16, 21, 3)).astype(np.uint8)
  ys = np.clip(xs + r.normal(0, 1, (2, 3, 1, 1, 1)) * r.normal(0, 25, xs.shape), 0, 255).astype(np.uint8)
  luma_all = lambda u: (u / 255.0) @ np.array([0.299, 0.587, 0.114])  # noqa: E731
  pairs = zip(luma_all(xs).reshape(6, 16, 21), luma_all(ys).reshape(6, 16, 21))
  want = np.mean([_ssim_bruteforce(p, q) for p, q in pairs])
  np.testing.assert_allclose(float(ssim(xs / 255.0, ys / 255.0)), want, rtol=1e-4)
  # the fidelity table's SSIM of uint8 frames (scaled to [0, 1] on the device): the same brute force
  from wmdagger_jax.aggregation import fidelity
  first = np.mean([_ssim_bruteforce(p, q) for p, q in zip(luma_all(xs[0]), luma_all(ys[0]))])
  np.testing.assert_allclose(fidelity.frame_ssim(xs[0], ys[0]), first, rtol=1e-4)
  # an image smaller than the window: one window of its smaller side
  small_a, small_b = luma_all(xs[0, 0, :7, :9]), luma_all(ys[0, 0, :7, :9])
  np.testing.assert_allclose(float(ssim(xs[0, 0, :7, :9] / 255.0, ys[0, 0, :7, :9] / 255.0)),
                             _ssim_bruteforce(small_a, small_b, win=7), rtol=1e-4)


def recording_dit(seen: dict, name: str):
  """A stand-in DiT for flow_training_loss: records (z, lam_frames) under seen[name], returns zero velocity."""
  def dit(z, cond, lam_frames, drop):
    seen[name] = (np.asarray(z), np.asarray(lam_frames))
    return jnp.zeros_like(z)
  return dit


def test_context_noise_augmentation_noises_each_context_frame_to_its_own_lambda():
  """flow_training_loss(context_noise=c): each clip's p context frames are (1 - l) x + l eps with their own
  l uniform in [0, c], the DiT receives those l as the context frames' lambdas, and the target frames'
  draws (lambda, noise) are the ones of the run without it; c = 0 is that run exactly."""
  from wmdagger_jax.models.world_model import flow_training_loss
  b, p, t = 64, 2, 5
  r = np.random.default_rng(0)
  lat = jnp.asarray(r.normal(size=(b, t, 2, 2, 3)), jnp.float32)
  cond = jnp.zeros((b, t, 2, 2, 7), jnp.float32)
  seen = {}
  fake_dit = functools.partial(recording_dit, seen)

  key = jax.random.key(11)
  l0 = flow_training_loss(fake_dit("off"), lat, cond, key, context_frames=p)[0]
  l_zero = flow_training_loss(fake_dit("zero"), lat, cond, key, context_frames=p, context_noise=0.0)[0]
  _, m = flow_training_loss(fake_dit("on"), lat, cond, key, context_frames=p, context_noise=0.4)
  assert float(l0) == float(l_zero) and "context_lambda_mean" not in flow_training_loss(
      fake_dit("x"), lat, cond, key, context_frames=p)[1]
  np.testing.assert_array_equal(seen["zero"][0], seen["off"][0])
  z_off, lam_off = seen["off"]
  z_on, lam_on = seen["on"]
  np.testing.assert_array_equal(lam_off[:, :p], 0.0)
  np.testing.assert_array_equal(z_off[:, :p], np.asarray(lat[:, :p]))  # clean context without it
  np.testing.assert_array_equal(z_on[:, p:], z_off[:, p:])  # the targets' draws are unchanged
  np.testing.assert_array_equal(lam_on[:, p:], lam_off[:, p:])
  lc = lam_on[:, :p]
  assert lc.min() >= 0.0 and lc.max() <= 0.4 and lc.std() > 0.05 and (lc[:, 0] != lc[:, 1]).all()
  assert abs(float(m["context_lambda_mean"]) - lc.mean()) < 1e-6
  # the context is the interpolation at those lambdas, against the noise of the same key (numpy formula)
  k_lam, k_eps = jax.random.split(jax.random.fold_in(key, 5))
  eps = np.asarray(jax.random.normal(k_eps, lat[:, :p].shape, lat.dtype))
  want = (1.0 - lc[..., None, None, None]) * np.asarray(lat[:, :p]) + lc[..., None, None, None] * eps
  np.testing.assert_allclose(z_on[:, :p], want, rtol=1e-6, atol=1e-6)
  np.testing.assert_allclose(lc, 0.4 * np.asarray(jax.random.uniform(k_lam, (b, p))), rtol=1e-6)


def test_residual_target_tokens_and_their_inverse():
  """world_model.target="residual": the DiT's targets are (z_{p+j} - z_{p-1}) / s (numpy), from_target
  inverts it from the context, "frame" is the latents themselves, and residual_scale is the RMS of the
  differences over the windows it is given (numpy brute force)."""
  from wmdagger_jax.models.world_model import from_target, residual_scale, to_target
  r = np.random.default_rng(3)
  lat = r.normal(size=(4, 5, 2, 3, 4)).astype(np.float32)
  p, s = 2, 0.37
  res = np.asarray(to_target(jnp.asarray(lat), p, "residual", s))
  np.testing.assert_allclose(res, (lat[:, p:] - lat[:, p - 1:p]) / s, rtol=1e-6, atol=1e-6)
  np.testing.assert_allclose(np.asarray(from_target(jnp.asarray(res), jnp.asarray(lat[:, :p]), "residual", s)),
                             lat[:, p:], rtol=1e-5, atol=1e-5)
  np.testing.assert_array_equal(np.asarray(to_target(jnp.asarray(lat), p, "frame", s)), lat[:, p:])
  np.testing.assert_array_equal(np.asarray(from_target(jnp.asarray(lat[:, p:]), jnp.asarray(lat[:, :p]))), lat[:, p:])
  flat = r.normal(size=(30, 2, 2, 3)).astype(np.float32)
  grid = np.stack([np.arange(i, i + 5) for i in range(26)])
  rows = np.array([0, 7, 7, 25])
  diffs = [flat[grid[n, j]] - flat[grid[n, p - 1]] for n in rows for j in range(p, 5)]
  np.testing.assert_allclose(residual_scale(flat, grid, p, rows), np.sqrt(np.mean(np.square(diffs))), rtol=1e-6)
  np.testing.assert_allclose(residual_scale(flat, grid, p),
                             np.sqrt(np.mean(np.square([flat[g[j]] - flat[g[p - 1]] for g in grid
                                                        for j in range(p, 5)]))), rtol=1e-6)


def test_residual_target_in_the_flow_loss_and_the_sampler(tiny_wm):
  """flow_training_loss(target="residual") noises the residual tokens with the frame run's draws
  (z = (1 - l) x + l eps, x the residual over s), the context unchanged; and a residual world model
  whose velocity is zero returns anchor + s * (the initial noise) for every target frame."""
  from wmdagger_jax.models.world_model import flow_training_loss
  b, p, t, s = 16, 2, 5, 0.5
  r = np.random.default_rng(1)
  lat = jnp.asarray(r.normal(size=(b, t, 2, 2, 3)), jnp.float32)
  cond = jnp.zeros((b, t, 2, 2, 7), jnp.float32)
  seen = {}
  fake_dit = functools.partial(recording_dit, seen)

  key = jax.random.key(2)
  l_frame = flow_training_loss(fake_dit("frame"), lat, cond, key, context_frames=p)[0]
  l_res = flow_training_loss(fake_dit("res"), lat, cond, key, context_frames=p, target="residual", residual_scale=s)[0]
  (z_f, lam), (z_r, lam_r) = seen["frame"], seen["res"]
  np.testing.assert_array_equal(lam, lam_r)
  np.testing.assert_array_equal(z_r[:, :p], np.asarray(lat[:, :p]))
  x, x_res = np.asarray(lat[:, p:]), (np.asarray(lat[:, p:]) - np.asarray(lat[:, p - 1:p])) / s
  l = lam[:, p:][..., None, None, None]
  eps = (z_f[:, p:] - (1 - l) * x) / l  # the frame run's noise
  np.testing.assert_allclose(z_r[:, p:], (1 - l) * x_res + l * eps, rtol=1e-4, atol=1e-4)
  assert abs(float(l_res) - float(l_frame)) > 1e-3  # the zero velocity's loss is against another target

  wm, params = tiny_wm
  spec = dataclasses.replace(wm.spec, target="residual", residual_scale=0.25)
  res_wm = WorldModel(spec, wm.latent_stats, wm.cond_scale)
  zero = jax.tree.map(jnp.zeros_like, params["dit"])  # zero output layers: zero velocity
  ctx = jnp.asarray(r.normal(size=(3, spec.context_frames, 4, 4, 4)), jnp.float32)
  c = jnp.zeros((3, spec.context_frames + spec.future_frames, 4, 4, 7), jnp.float32)
  got = np.asarray(res_wm.sample_latents(zero, ctx, c, jax.random.key(5), 4, "euler"))
  z1 = np.asarray(jax.random.normal(jax.random.key(5), (3, spec.future_frames, 4, 4, 4)))
  np.testing.assert_allclose(got, np.asarray(ctx[:, -1:]) + 0.25 * z1, rtol=1e-5, atol=1e-5)
  frame_got = np.asarray(wm.sample_latents(zero, ctx, c, jax.random.key(5), 4, "euler"))
  np.testing.assert_allclose(frame_got, z1, rtol=1e-5, atol=1e-5)


def test_spec_round_trip_keeps_the_target_and_reads_older_specs():
  from wmdagger_jax.models.world_model import WorldModelSpec
  spec = dataclasses.replace(make_spec(p=1, q=2, size=16), target="residual", residual_scale=0.31)
  assert WorldModelSpec.from_dict(spec.to_dict()) == spec
  old = spec.to_dict()
  del old["target"], old["residual_scale"]
  assert WorldModelSpec.from_dict(old).target == "frame" and WorldModelSpec.from_dict(old).residual_scale == 1.0
  with pytest.raises(ValueError, match="world_model.target='delta'"):
    dataclasses.replace(spec, target="delta")


def test_reprojected_context_is_opencvs_remap_of_the_anchor_latent():
  """reprojected_context: per frame, the anchor (last context) latent sampled where each latent cell looks
  through the table's plane (geometry.plane_maps on the latent grid), as cv2.remap samples it with a zero
  border, and the weight of the inside cells (cv2.remap of ones); the anchor's own frame gets the anchor
  back; a spec whose DiT takes another channel count is refused."""
  base = make_spec(p=2, q=2, size=16)
  spec = dataclasses.replace(base, reproject_plane_z=0.0,
                             dit=dataclasses.replace(base.dit, cond_channels=7 + 4 + 1))
  cam, he = sp.make_camera(16), np.eye(4, dtype=np.float32)
  acts = make_actions(2, 4, seed=2)
  anchor = np.random.default_rng(0).normal(size=(2, 4, 4, 4)).astype(np.float32)
  got = np.asarray(jax.jit(lambda a, x: reprojected_context(spec, x, a, cam, he))(jnp.asarray(acts), anchor))
  assert got.shape == (2, 4, 4, 4, 5)
  small = cam.resize(4, 4)
  for b in range(2):
    T = np.asarray(geometry.camera_pose(geometry.action_to_matrix(jnp.asarray(acts[b])), jnp.asarray(he)))
    for t in range(4):
      uv, valid = map(np.asarray, geometry.plane_maps(small, jnp.asarray(T[1]), jnp.asarray(T[t])))
      mx = np.where(valid, uv[..., 0] - 0.5, -10).astype(np.float32)
      my = np.where(valid, uv[..., 1] - 0.5, -10).astype(np.float32)
      ref = cv2.remap(anchor[b], mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
      ones = cv2.remap(np.ones((4, 4), np.float32), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                       borderValue=0)
      np.testing.assert_allclose(got[b, t, ..., :4], ref, atol=2e-3)
      np.testing.assert_allclose(got[b, t, ..., 4], ones, atol=2e-3)
  np.testing.assert_allclose(got[:, 1, ..., :4], anchor, atol=1e-4)  # the anchor seen from itself
  with pytest.raises(ValueError, match="condition channels"):
    dataclasses.replace(base, reproject_plane_z=0.0)


def test_a_world_model_on_its_reprojected_context_trains_and_rolls_out():
  """world_model.reproject_condition: the spec from the config takes 7 + C + 1 condition channels and
  keeps the plane in its dict; scaled_conditions needs the context (a clear error without it) and ends with
  reprojected_context of the last context latent; one train step runs and a rollout has its shape."""
  from wmdagger_jax import config as wm_config
  from wmdagger_jax.models.world_model import WorldModelSpec
  cfg = wm_config.base_config("push", "tiny")
  cfg.world_model.reproject_condition = True
  cfg.data.table_plane_z = 0.01
  spec_cfg = WorldModelSpec.from_config(cfg)
  assert spec_cfg.reproject_plane_z == 0.01 and spec_cfg.dit.cond_channels == 7 + cfg.tokenizer.latent_channels + 1
  assert WorldModelSpec.from_dict(spec_cfg.to_dict()) == spec_cfg
  assert WorldModelSpec.from_dict({k: v for k, v in make_spec().to_dict().items() if k != "reproject_plane_z"}) \
      == make_spec()  # a world model saved before the key: the ray map alone
  base = make_spec(p=1, q=2, size=16)
  spec = dataclasses.replace(base, reproject_plane_z=0.0, dit=dataclasses.replace(base.dit, cond_channels=12))
  wm = WorldModel(spec, LatentStats.identity(4), np.full(7, 0.5, np.float32))
  params = wm.init_params(jax.random.key(0))
  cam, he = sp.make_camera(16), jnp.eye(4)
  acts = jnp.asarray(make_actions(2, 3))
  ctx = jnp.asarray(np.random.default_rng(1).normal(size=(2, 1, 4, 4, 4)), jnp.float32)
  with pytest.raises(ValueError, match="reproject_condition"):
    wm.scaled_conditions(acts, cam, he)
  cond = np.asarray(jax.jit(lambda a, c: wm.scaled_conditions(a, cam, he, c))(acts, ctx))
  assert cond.shape == (2, 3, 4, 4, 12)
  np.testing.assert_allclose(cond[..., :7], np.asarray(conditions(spec, acts, cam, he)) / 0.5, atol=1e-4)
  np.testing.assert_allclose(cond[..., 7:], np.asarray(reprojected_context(spec, ctx[:, 0], acts, cam, he)), atol=1e-4)
  lat = jnp.asarray(np.random.default_rng(2).normal(size=(2, 3, 4, 4, 4)), jnp.float32)
  loss_fn = jax.jit(lambda prm, a, x: flow_training_loss(wm.dit(prm), x, wm.scaled_conditions(a, cam, he, x[:, :1]),
                                                         jax.random.key(0), context_frames=1)[0])
  loss, grads = jax.jit(jax.value_and_grad(lambda prm: loss_fn(prm, acts, lat)))(params["dit"])
  assert np.isfinite(float(loss)) and np.isfinite(float(sum(jnp.abs(g).sum() for g in jax.tree.leaves(grads))))
  frames = (np.random.default_rng(3).random((2, 1, 16, 16, 3)) * 255).astype(np.uint8)
  out = wm.rollout(params, frames, make_actions(2, 5), cam, he, jax.random.key(1), num_steps=2)
  assert out.shape == (2, 4, 16, 16, 3) and out.dtype == np.uint8
