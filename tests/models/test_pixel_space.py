"""tokenizer.kind = "pixels": the world model on the frames themselves (models/tokenizer.py).

Checked against numpy: the "latents" are the pixels in [-1, 1], normalised by their per-channel mean
and std over the training frames; the round trip is exact; nothing is trained or saved as weights;
the DiT's grid is the image; a world model trains and predicts in that space, and a config that
does not fit (patch size, spec fields) is refused with a message naming the key.
"""

import json

import jax
import numpy as np
import pytest
from flax import nnx

import synthetic_plane as sp

from wmdagger_jax import config as wm_config
from wmdagger_jax.models.tokenizer import VAE, TokenizerSpec, round_trip
from wmdagger_jax.models.world_model import WorldModelSpec
from wmdagger_jax.training.tokenizer import encode_frames, load_tokenizer, train_tokenizer
from wmdagger_jax.training.world_model import load_world_model, train_world_model

SIZE = 32


def _config(**wm):
  c = wm_config.base_config(variant="tiny")
  c.sim.image_size = (SIZE, SIZE)
  c.data.update(context_frames=2, future_frames=2)
  c.tokenizer.kind = "pixels"
  c.world_model.update(steps=3, batch_size=4, warmup_steps=1, hidden_size=32, depth=1, num_heads=2,
                       patch_size=8, checkpoint_every=10**6, sample_every=10**6, sample_steps=2, **wm)
  c.run.progress = False
  wm_config.validate_config(c)
  return c


def test_spec_and_module_have_no_network():
  spec = TokenizerSpec.from_config(_config().tokenizer)
  assert (spec.kind, spec.downsample, spec.latent_channels) == ("pixels", 1, 3)
  assert TokenizerSpec.from_dict(json.loads(json.dumps(spec.to_dict()))) == spec
  assert TokenizerSpec.from_dict({"downsample": 4, "latent_channels": 4, "base_channels": 8,
                                  "dtype": "float32"}).kind == "vae"  # tokenizer.json written before `kind`
  with pytest.raises(ValueError, match="downsample 1 and 3 latent channels"):
    TokenizerSpec(4, 4, 8, kind="pixels")
  with pytest.raises(ValueError, match="tokenizer.kind='conv'"):
    TokenizerSpec(kind="conv")
  vae = VAE(spec, rngs=nnx.Rngs(0))
  assert not vae.trainable and len(jax.tree.leaves(nnx.state(vae, nnx.Param))) == 0
  img = np.random.default_rng(0).integers(0, 256, (3, SIZE, SIZE, 3)).astype(np.uint8)
  mean, logvar = vae.encode(img / 127.5 - 1.0)
  np.testing.assert_allclose(np.asarray(mean), img / 127.5 - 1.0, atol=1e-6)
  assert float(np.max(np.asarray(logvar))) <= -30.0
  np.testing.assert_array_equal(np.asarray(round_trip(vae, img)), img)


def test_world_model_spec_grid_is_the_image():
  spec = WorldModelSpec.from_config(_config())
  assert spec.latent_hw == (SIZE, SIZE) and spec.dit.latent_channels == 3
  assert spec.dit.tokens_per_frame == (SIZE // 8) ** 2
  c = _config()
  c.unlock()
  c.world_model.patch_size = 5  # 32 px is not a multiple of 5 (downsample 1: the image itself is the grid)
  with pytest.raises(ValueError, match="downsample 1 for tokenizer.kind='pixels'"):
    wm_config.validate_config(c)


def test_pixel_space_world_model_trains_and_predicts(tmp_path):
  c = _config()
  eps = sp.make_episodes(3, 12, SIZE, seed=1)
  frames = np.concatenate([e["image"] for e in eps])
  summary = train_tokenizer(c, frames, tmp_path / "tok")
  assert summary["kind"] == "pixels" and summary["steps"] == 0 and summary["recon_psnr_db"] == 100.0
  assert not (tmp_path / "tok" / "params").exists() and not (tmp_path / "tok" / "checkpoints").exists()
  vae, stats = load_tokenizer(tmp_path / "tok")
  x = frames.reshape(-1, 3) / 127.5 - 1.0  # the numpy reference of the latent statistics
  np.testing.assert_allclose(stats.shift, x.mean(0), atol=1e-5)
  np.testing.assert_allclose(stats.scale, x.std(0), atol=1e-5)
  np.testing.assert_allclose(encode_frames(vae, frames[:5]), frames[:5] / 127.5 - 1.0, atol=1e-6)

  train_world_model(c, eps, tmp_path / "tok", tmp_path / "wm")
  wm, params, camera, hand_eye = load_world_model(tmp_path / "wm", tmp_path / "tok")
  z = np.asarray(wm.encode(params["tokenizer"], frames[:4]))
  np.testing.assert_allclose(z, (frames[:4] / 127.5 - 1.0 - x.mean(0)) / x.std(0), atol=1e-4)
  np.testing.assert_array_equal(wm.reconstruct(params, frames[:4]), frames[:4])
  ep = eps[0]
  ctx = ep["image"][None, :2]
  acts = np.concatenate([ep["pose"][None, :4], ep["gripper"][None, :4, None]], -1)
  out = np.asarray(wm.predict(params, ctx, acts, camera, hand_eye, jax.random.key(0), num_steps=2))
  assert out.shape == (1, 2, SIZE, SIZE, 3) and out.dtype == np.uint8
