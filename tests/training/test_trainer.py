"""The one fit loop (training/trainer.py), driven the way a fourth model would: a model, its loss and
its batches in one place. It learns, saves its EMA weights, resumes to the same weights as an
uninterrupted run, and shares one compiled step between fits of the same step key."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from wmdagger_jax.training import params as params_lib
from wmdagger_jax.training import trainer

W_TRUE = np.linspace(-1, 1, 12).reshape(4, 3).astype(np.float32)


def _data(n=64):
  x = np.random.default_rng(0).normal(size=(n, 4)).astype(np.float32)
  return {"x": x, "y": x @ W_TRUE}


def _fc(**kw):
  fc = trainer.FitConfig(name="toy", steps=60, batch_size=16, learning_rate=0.05, warmup_steps=2, weight_decay=0.0,
                         grad_clip=1.0, ema_decay=0.5, ema_bias_correction=True, checkpoint_every=0)
  return dataclasses.replace(fc, **kw)


def _model():
  return params_lib.init_module(lambda: nnx.Linear(4, 3, rngs=nnx.Rngs(0)))


def _make_loss(graphdef):
  def loss(p, batch, rng):
    err = nnx.merge(graphdef, p)(batch["x"]) - batch["y"]
    mse = jnp.mean(err ** 2)
    return mse, {"mse": mse}
  return loss


def test_fit_learns_saves_and_resumes_bit_for_bit(tmp_path):
  logs = []
  data = _data()
  full = trainer.fit(_model(), _make_loss, trainer.host_batches(data, 16, seed=1), _fc(),
                     rng=jax.random.key(0), checkpoint_dir=tmp_path / "a" / "ckpt", params_dir=tmp_path / "a" / "params",
                     log=lambda s, v: logs.append(v["loss"]), log_every=10)
  assert logs[-1] < 0.05 * logs[0] and full.last_metrics["loss"] == logs[-1] and full.num_params == 15
  restored = params_lib.load_params(tmp_path / "a" / "params", full.ema_params)
  jax.tree.map(np.testing.assert_array_equal, restored, full.ema_params)
  # killed after step 31 (the last checkpoint: step 30), then the same call resumes from it
  def die(step, state):
    raise KeyboardInterrupt

  with pytest.raises(KeyboardInterrupt):
    trainer.fit(_model(), _make_loss, trainer.host_batches(data, 16, seed=1), _fc(checkpoint_every=30),
                rng=jax.random.key(0), checkpoint_dir=tmp_path / "b" / "ckpt", hooks=[(31, die)])
  resumed = trainer.fit(_model(), _make_loss, trainer.host_batches(data, 16, seed=1), _fc(checkpoint_every=30),
                        rng=jax.random.key(0), checkpoint_dir=tmp_path / "b" / "ckpt")
  jax.tree.map(np.testing.assert_array_equal, resumed.ema_params, full.ema_params)


def test_fits_with_one_step_key_share_the_compiled_step(tmp_path):
  calls = []

  def counting(graphdef):
    calls.append(1)
    return _make_loss(graphdef)

  for i, seed in enumerate((1, 2)):  # other data, same model and settings: one compile
    trainer.fit(_model(), counting, trainer.host_batches(_data(), 16, seed=seed), _fc(steps=4),
                rng=jax.random.key(0), checkpoint_dir=tmp_path / str(i), step_key="toy")
  assert len(calls) == 1
  trainer.fit(_model(), counting, trainer.host_batches(_data(), 16, seed=1), _fc(steps=4, learning_rate=0.01),
              rng=jax.random.key(0), checkpoint_dir=tmp_path / "other", step_key="toy")
  assert len(calls) == 2  # another schedule is another step


def test_fit_config_reads_a_section():
  from wmdagger_jax import config as wm_config
  c = wm_config.base_config(variant="tiny")
  tok = trainer.FitConfig.from_section(c.tokenizer, "tokenizer")
  assert tok.grad_clip == 1.0 and tok.steps == c.tokenizer.steps and tok.ema_decay == c.tokenizer.ema_decay
  assert trainer.FitConfig.from_section(c.policy, "policy").grad_clip == c.policy.grad_clip
  with pytest.raises(ValueError, match="toy.batch_size=3 must be divisible"):
    trainer.fit(_model(), _make_loss, trainer.host_batches(_data(), 3, seed=0), _fc(batch_size=3),
                rng=jax.random.key(0), checkpoint_dir="/nonexistent", mesh=_FakeMesh())


class _FakeMesh:
  """A mesh of two devices, for the divisibility check only."""

  class devices:  # noqa: N801
    size = 2
