"""Tiny world models shared by tests/models and tests/training: a spec, random per-frame actions on a
random walk, and a randomly initialised WorldModel whose prediction depends on its inputs."""

import jax
import numpy as np
import synthetic_plane as sp

from wmdagger_jax.models.dit import DiTSpec
from wmdagger_jax.models.tokenizer import LatentStats, TokenizerSpec
from wmdagger_jax.models.world_model import WorldModel, WorldModelSpec


def make_spec(p=1, q=2, size=16, injection="concat", attention="full"):
  tok = TokenizerSpec(4, 4, 8)
  dit = DiTSpec(latent_channels=4, latent_hw=(size // 4, size // 4), num_frames=p + q, patch_size=2, hidden_size=32,
                depth=2, num_heads=2, cond_injection=injection, attention=attention)
  return WorldModelSpec(p, q, (size, size), tok, dit)


def make_actions(b, t, seed=0):
  r = np.random.default_rng(seed)
  poses = np.stack([sp.random_walk(r, t) for _ in range(b)])
  return np.concatenate([poses, np.ones((b, t, 1), np.float32)], -1)


def make_tiny_wm():
  """(WorldModel of make_spec(p=1, q=2, size=16), params) with non-trivial output layers."""
  spec = make_spec(p=1, q=2, size=16)
  wm = WorldModel(spec, LatentStats((0.1,) * 4, (2.0,) * 4), np.full(7, 0.5, np.float32))
  params = wm.init_params(jax.random.key(0))
  # Make the (zero-initialised) output layers non-trivial so the prediction depends on the inputs.
  perturb = jax.jit(lambda t: jax.tree.map(lambda x: x + 0.05 * jax.random.normal(jax.random.key(x.size), x.shape), t))
  params["dit"] = perturb(params["dit"])
  return wm, params
