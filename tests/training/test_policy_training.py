"""Policy training (training/policy.py): a memorisation run (loss falls, the step compiles once),
save/load round trip, chunk execution, the flow head, the README's snippet."""

import pathlib
import re
import shutil

import chex
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from policy_cases import make_episode, tiny_config

from wmdagger_jax import workdir
from wmdagger_jax.data import windows
from wmdagger_jax.models import policy as pm
from wmdagger_jax.models import tokenizer as tm
from wmdagger_jax.training import params as params_lib
from wmdagger_jax.training import policy as pt
from wmdagger_jax.training import tokenizer as tt


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
  r = np.random.default_rng(0)
  eps = [make_episode(r) for _ in range(2)]
  out = tmp_path_factory.mktemp("policy")
  cfg = tiny_config(steps=90)
  logs = []
  orig = pt.make_loss

  def wrapped_make_loss(graphdef, pc):
    return chex.assert_max_traces(orig(graphdef, pc), n=1)  # the loss is traced once: one compile

  pt.make_loss = wrapped_make_loss
  try:
    summary = pt.train_policy(eps, out, cfg, seed=0, log=lambda s, v: logs.append((s, v["loss"])))
  finally:
    pt.make_loss = orig
  return eps, out, cfg, summary, logs


def test_memorisation_loss_decreases_and_compiles_once(trained):
  _, _, _, summary, logs = trained
  assert summary["steps"] == 90
  first, last = logs[0][1], logs[-1][1]
  assert last < 0.1 * first, logs


def test_load_policy_acts_like_the_expert(trained):
  eps, out, cfg, _, _ = trained
  policy = pt.load_policy(out)
  assert policy.horizon == 4 and policy.execute_steps == 2
  ep = eps[0]
  chunk = np.asarray(policy.jitted(jnp.asarray(ep["image"]), jnp.asarray(ep["pose"])))  # [T, 4, 8]
  assert chunk.shape == (12, 4, 8)
  # the expert's absolute chunk at every step (last action repeated past the end)
  T = len(ep["action"])
  ref = np.stack([ep["action"][np.minimum(np.arange(t, t + 4), T - 1)] for t in range(T)])
  valid = (np.arange(T)[:, None] + np.arange(4)[None]) < T  # padded steps are not supervised (masked)
  assert np.abs(chunk[..., :3] - ref[..., :3])[valid].max() < 0.01  # metres
  dots = np.abs((chunk[..., 3:7] * ref[..., 3:7]).sum(-1))
  assert dots[valid].min() > 0.999
  assert np.abs(chunk[..., 7] - ref[..., 7])[valid].max() < 0.25
  # same result without jit, and it is the unnormalised network output through chunk_to_absolute
  direct = policy(ep["image"][:3], ep["pose"][:3])
  raw = policy.normalized_chunk(jnp.asarray(ep["image"][:3]), jnp.asarray(ep["pose"][:3]))
  manual = windows.chunk_to_absolute(ep["pose"][:3], windows.unnormalize(raw, policy.action_stats),
                                     policy.action_mode, policy.rotation_repr)
  np.testing.assert_allclose(np.asarray(direct), np.asarray(manual), atol=1e-5)
  np.testing.assert_allclose(np.asarray(direct), chunk[:3], atol=1e-4)


def test_resume_is_a_noop_when_complete(trained):
  eps, out, cfg, summary, _ = trained
  again = pt.train_policy(eps, out, cfg, seed=0)
  assert again["steps"] == summary["steps"]


def test_flow_head_trains_and_samples(tmp_path):
  r = np.random.default_rng(2)
  eps = [make_episode(r)]
  cfg = tiny_config(head="flow", steps=30)
  logs = []
  pt.train_policy(eps, tmp_path, cfg, seed=1, log=lambda s, v: logs.append(v["loss"]))
  assert logs[-1] < logs[0]
  policy = pt.load_policy(tmp_path)
  a = np.asarray(policy.jitted(jnp.asarray(eps[0]["image"][:2]), jnp.asarray(eps[0]["pose"][:2])))
  assert a.shape == (2, 4, 8) and np.isfinite(a).all()
  np.testing.assert_allclose(np.linalg.norm(a[..., 3:7], axis=-1), 1.0, atol=1e-5)


def test_errors_name_the_problem(tmp_path):
  with pytest.raises(FileNotFoundError, match="no trained policy"):
    pt.load_policy(tmp_path)
  with pytest.raises(ValueError, match="image_size"):
    pm.PolicyNet(image_size=(36, 36), horizon=2, action_dim=10, encoder_channels=(8, 8, 8), rngs=nnx.Rngs(0))
  with pytest.raises(ValueError, match="policy.head"):
    pm.PolicyNet(image_size=(32, 32), horizon=2, action_dim=10, head="x", rngs=nnx.Rngs(0))


def test_readme_snippet_loads_and_acts(trained):
  """The README's three lines, run as written (only the folder and the observation are ours)."""
  eps, out, _, _, _ = trained
  readme = (pathlib.Path(__file__).parents[2] / "README.md").read_text()
  block = re.search(r"```python\n(from wmdagger_jax.training.policy import load_policy\n.*?)```", readme, re.S).group(1)
  assert len(block.strip().splitlines()) == 3
  ep = eps[0]
  scope = {"image": ep["image"][5], "pose": ep["pose"][5], "gripper": ep["gripper"][5]}
  exec(block.replace('"runs/push/policy/wm_dagger"', repr(str(out))), scope)
  policy = pt.load_policy(out)
  assert scope["chunk"].shape == (1, policy.horizon, 8)
  np.testing.assert_allclose(np.asarray(scope["chunk"]), np.asarray(policy.jitted(ep["image"][5:6], ep["pose"][5:6])),
                             atol=1e-5)


def _random_tokenizer(path) -> tm.VAE:
  """A randomly initialised tokenizer saved as the tokenizer stage saves one (tokenizer.json, params/)."""
  spec = tm.TokenizerSpec(downsample=4, latent_channels=4, base_channels=8)
  vae = params_lib.init_module(lambda: tm.VAE(spec, rngs=nnx.Rngs(3)))
  params_lib.save_params(path / "params", nnx.state(vae, nnx.Param))
  workdir.write_json(path / tt.META_FILE,
                     {"spec": spec.to_dict(), "latent_stats": tm.LatentStats.identity(4).to_dict()})
  return vae


def _reference_round_trip(vae, images):
  """decode(posterior mean of encode(x)) with the pixel scaling and uint8 rounding in numpy."""
  x = np.asarray(images, np.float64) / 127.5 - 1.0
  mean = vae.encode(jnp.asarray(x, jnp.float32))[0]
  y = np.asarray(vae.decode(mean), np.float64)
  return np.clip(np.round((y + 1.0) * 127.5), 0, 255).astype(np.uint8)


def test_image_roundtrip_alike_in_training_and_when_acting(tmp_path):
  r = np.random.default_rng(5)
  eps = [make_episode(r), make_episode(r, T=9)]  # unequal lengths: the training pass splits one array back
  vae = _random_tokenizer(tmp_path / "tok")
  ref = [_reference_round_trip(vae, ep["image"]) for ep in eps]
  host = tt.round_trip_frames(vae, eps[0]["image"], batch=5)  # batches of 5, the last one short
  assert host.dtype == np.uint8 and host.shape == eps[0]["image"].shape
  assert np.abs(host.astype(int) - ref[0]).max() <= 1 and np.mean(host != ref[0]) < 1e-3  # float rounding ties
  assert np.abs(ref[0].astype(int) - eps[0]["image"]).mean() > 10  # a random VAE: the round trip matters

  cfg = tiny_config(steps=20)
  cfg.policy.image_roundtrip = True
  with pytest.raises(ValueError, match="tokenizer_dir"):
    pt.train_policy(eps, tmp_path / "no_tok", cfg, seed=0)
  pt.train_policy(eps, tmp_path / "rt", cfg, seed=0, tokenizer_dir=tmp_path / "tok")
  # the same training on the round-tripped images, the option off: the same weights
  pt.train_policy([{**ep, "image": tt.round_trip_frames(vae, ep["image"])} for ep in eps], tmp_path / "plain",
                  tiny_config(steps=20), seed=0)
  shutil.rmtree(tmp_path / "tok")  # the policy carries its tokenizer
  rt, plain = pt.load_policy(tmp_path / "rt"), pt.load_policy(tmp_path / "plain")
  assert rt.meta["image_roundtrip"] and not plain.meta["image_roundtrip"]
  chex.assert_trees_all_close(nnx.to_pure_dict(rt.params), nnx.to_pure_dict(plain.params), atol=1e-6)
  assert rt.signature != plain.signature and set(rt.variables) == set(plain.variables) | {"tokenizer"}
  # acting: the raw camera image through the round trip the training images went through first
  img, pose = eps[1]["image"][:4], eps[1]["pose"][:4]
  np.testing.assert_allclose(np.asarray(rt.jitted(img, pose)),
                             np.asarray(plain.jitted(tt.round_trip_frames(vae, img), pose)), atol=1e-5)
  assert np.abs(np.asarray(rt.jitted(img, pose)) - np.asarray(plain.jitted(img, pose))).max() > 1e-3


def test_roundtrip_augment_adds_round_tripped_copies_of_the_camera_episodes_only(tmp_path):
  """policy.roundtrip_augment: the same weights as the option off on the episodes plus a round-tripped
  copy of each one that is no D_virtual clip (meta "clip"), appended after them; the policy carries no
  tokenizer and acts on the raw frames."""
  r = np.random.default_rng(7)
  demo, dagger = make_episode(r), make_episode(r, T=9)
  clip = {**make_episode(r, T=10), "meta": {"clip": 3, "pivot": 2}}
  vae = _random_tokenizer(tmp_path / "tok")
  cfg = tiny_config(steps=20)
  cfg.policy.roundtrip_augment = True
  with pytest.raises(ValueError, match="roundtrip_augment=True: train_policy needs tokenizer_dir"):
    pt.train_policy([demo], tmp_path / "no_tok", cfg, seed=0)
  assert not pt.is_synthesised(demo) and pt.is_synthesised(clip)
  aug = pt.train_policy([demo, clip, dagger], tmp_path / "aug", cfg, seed=0, tokenizer_dir=tmp_path / "tok")
  copies = [{**ep, "image": _reference_round_trip(vae, ep["image"])} for ep in (demo, dagger)]
  plain = pt.train_policy([demo, clip, dagger, *copies], tmp_path / "plain", tiny_config(steps=20), seed=0)
  assert aug["episodes"] == plain["episodes"] == 5 and aug["samples"] == plain["samples"]
  shutil.rmtree(tmp_path / "tok")
  a, b = pt.load_policy(tmp_path / "aug"), pt.load_policy(tmp_path / "plain")
  assert a.meta["roundtrip_augment"] and not a.meta["image_roundtrip"] and "roundtrip_augment" not in b.meta
  assert a.tokenizer_graphdef is None and not (tmp_path / "aug" / pt.TOKENIZER_DIR).exists()
  # the round trip's float ties (<= 1 grey level in < 0.1 % of pixels) move the weights a little at most
  chex.assert_trees_all_close(nnx.to_pure_dict(a.params), nnx.to_pure_dict(b.params), atol=1e-3)
  img, pose = demo["image"][:4], demo["pose"][:4]
  np.testing.assert_allclose(np.asarray(a.jitted(img, pose)), np.asarray(b.jitted(img, pose)), atol=1e-3)


def test_image_roundtrip_through_a_pixels_tokenizer_is_the_identity(tmp_path):
  """tokenizer.kind='pixels' has no weights: the policy saves its tokenizer.json alone, loads without
  the run's tokenizer directory, and acts as the same policy trained without the round trip."""
  r = np.random.default_rng(6)
  eps = [make_episode(r), make_episode(r, T=9)]
  spec = tm.TokenizerSpec(downsample=1, latent_channels=3, base_channels=8, kind="pixels")
  workdir.write_json(tmp_path / "tok" / tt.META_FILE,
                     {"spec": spec.to_dict(), "latent_stats": tm.LatentStats.identity(3).to_dict()})
  cfg = tiny_config(steps=20)
  cfg.policy.image_roundtrip = True
  pt.train_policy(eps, tmp_path / "rt", cfg, seed=0, tokenizer_dir=tmp_path / "tok")
  pt.train_policy(eps, tmp_path / "plain", tiny_config(steps=20), seed=0)
  assert not (tmp_path / "rt" / pt.TOKENIZER_DIR / "params").exists()
  shutil.rmtree(tmp_path / "tok")
  rt, plain = pt.load_policy(tmp_path / "rt"), pt.load_policy(tmp_path / "plain")
  chex.assert_trees_all_close(nnx.to_pure_dict(rt.params), nnx.to_pure_dict(plain.params), atol=1e-6)
  img, pose = eps[1]["image"][:4], eps[1]["pose"][:4]
  np.testing.assert_allclose(np.asarray(rt.jitted(img, pose)), np.asarray(plain.jitted(img, pose)), atol=1e-5)
