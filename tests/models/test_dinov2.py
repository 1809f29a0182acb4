"""DINOv2 in Flax: converter + network parity against transformers' torch Dinov2Model (random weights),
torch's bicubic kernel port, checkpoint errors, preprocessing."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from safetensors.numpy import save_file

from wmdagger_jax.models import dinov2, dinov2_convert


def _random_hf_checkpoint(rng, d=32, layers=2, mlp=128, grid=5, patch=14, registers=0):
  sd = {"embeddings.cls_token": rng.normal(size=(1, 1, d)),
        "embeddings.mask_token": rng.normal(size=(1, d)),
        "embeddings.position_embeddings": rng.normal(size=(1, 1 + grid * grid, d)),
        "embeddings.patch_embeddings.projection.weight": rng.normal(size=(d, 3, patch, patch)) * 0.05,
        "embeddings.patch_embeddings.projection.bias": rng.normal(size=(d,)),
        "layernorm.weight": rng.normal(size=(d,)), "layernorm.bias": rng.normal(size=(d,))}
  if registers:
    sd["embeddings.register_tokens"] = rng.normal(size=(1, registers, d))
  for i in range(layers):
    p = f"encoder.layer.{i}."
    for n in ("query", "key", "value"):
      sd[f"{p}attention.attention.{n}.weight"] = rng.normal(size=(d, d)) * 0.1
      sd[f"{p}attention.attention.{n}.bias"] = rng.normal(size=(d,))
    sd[p + "attention.output.dense.weight"] = rng.normal(size=(d, d)) * 0.1
    sd[p + "attention.output.dense.bias"] = rng.normal(size=(d,))
    sd[p + "mlp.fc1.weight"], sd[p + "mlp.fc1.bias"] = rng.normal(size=(mlp, d)) * 0.1, rng.normal(size=(mlp,))
    sd[p + "mlp.fc2.weight"], sd[p + "mlp.fc2.bias"] = rng.normal(size=(d, mlp)) * 0.1, rng.normal(size=(d,))
    for n in (1, 2):
      sd[f"{p}norm{n}.weight"], sd[f"{p}norm{n}.bias"] = rng.normal(size=(d,)), rng.normal(size=(d,))
      sd[f"{p}layer_scale{n}.lambda1"] = rng.normal(size=(d,))
  return {k: v.astype(np.float32) for k, v in sd.items()}


def _to_hub_layout(sd):
  out = {"cls_token": sd["embeddings.cls_token"], "pos_embed": sd["embeddings.position_embeddings"],
         "mask_token": sd["embeddings.mask_token"],
         "patch_embed.proj.weight": sd["embeddings.patch_embeddings.projection.weight"],
         "patch_embed.proj.bias": sd["embeddings.patch_embeddings.projection.bias"],
         "norm.weight": sd["layernorm.weight"], "norm.bias": sd["layernorm.bias"]}
  if "embeddings.register_tokens" in sd:
    out["register_tokens"] = sd["embeddings.register_tokens"]
  i = 0
  while f"encoder.layer.{i}.norm1.weight" in sd:
    p, q = f"encoder.layer.{i}.", f"blocks.{i}."
    for kind in ("weight", "bias"):
      out[q + "attn.qkv." + kind] = np.concatenate(
          [sd[f"{p}attention.attention.{n}.{kind}"] for n in ("query", "key", "value")], 0)
      out[q + "attn.proj." + kind] = sd[p + "attention.output.dense." + kind]
      for n in ("norm1", "norm2", "mlp.fc1", "mlp.fc2"):
        out[f"{q}{n}.{kind}"] = sd[f"{p}{n}.{kind}"]
    out[q + "ls1.gamma"], out[q + "ls2.gamma"] = sd[p + "layer_scale1.lambda1"], sd[p + "layer_scale2.lambda1"]
    i += 1
  return out


def _cls(model, pixels):
  graphdef, state = nnx.split(model)
  return np.asarray(jax.jit(lambda s, x: nnx.merge(graphdef, s)(x))(state, pixels))


# ---------------------------------------------------------------------------------------------- no torch


def test_hub_layout_converts_like_hf_layout():
  sd = _random_hf_checkpoint(np.random.default_rng(0), registers=4)
  cfg_a, a = dinov2_convert.convert(sd, image_size=56)
  cfg_b, b = dinov2_convert.convert(_to_hub_layout(sd), image_size=56)
  assert cfg_a == cfg_b and cfg_a.num_registers == 4 and cfg_a.grid == 4
  assert set(a) == set(b)
  for k in a:
    np.testing.assert_array_equal(a[k], b[k], err_msg=str(k))


def test_checkpoint_errors_name_the_problem(tmp_path):
  with pytest.raises(FileNotFoundError, match="does not exist"):
    dinov2_convert.load_model(tmp_path / "nope.safetensors")
  bad = tmp_path / "bad.safetensors"
  bad.write_bytes(b"this is not a safetensors file")
  with pytest.raises(ValueError, match="not a readable safetensors"):
    dinov2_convert.load_model(bad)
  sd = _random_hf_checkpoint(np.random.default_rng(1))
  wrong = dict(sd)
  del wrong["encoder.layer.1.mlp.fc2.bias"]
  with pytest.raises(ValueError, match=r"encoder\.layer\.1\.mlp\.fc2\.bias"):
    dinov2_convert.convert(wrong)
  wrong = dict(sd, **{"encoder.layer.0.attention.attention.key.weight": np.zeros((32, 31), np.float32)})
  with pytest.raises(ValueError, match=r"attention\.attention\.key\.weight.*shape"):
    dinov2_convert.convert(wrong)
  with pytest.raises(ValueError, match="not a DINOv2 checkpoint"):
    dinov2_convert.convert({"foo": np.zeros(3, np.float32)})


def test_vit_s_parameter_count():
  model = nnx.eval_shape(lambda: dinov2.Dinov2(dinov2.Dinov2Config(image_size=518), rngs=nnx.Rngs(0)))
  assert dinov2.num_params(model) == 22_056_576  # docs/data_formats.md#dinov2-weights, facebook/dinov2-small


def test_embed_preprocessing_matches_manual_normalisation(tmp_path):
  sd = _random_hf_checkpoint(np.random.default_rng(2))
  save_file(sd, str(tmp_path / "model.safetensors"))
  model = dinov2_convert.load_model(tmp_path, image_size=28)  # a directory holding model.safetensors
  imgs = np.random.default_rng(3).integers(0, 256, (2, 28, 28, 3), dtype=np.uint8)
  graphdef, state = nnx.split(model)
  got = np.asarray(jax.jit(dinov2.embed_fn, static_argnums=0)(graphdef, state, jnp.asarray(imgs)))
  x = (imgs / 255.0 - np.array(dinov2.IMAGENET_MEAN)) / np.array(dinov2.IMAGENET_STD)
  np.testing.assert_allclose(got, _cls(model, jnp.asarray(x, jnp.float32))[:, 0], atol=1e-5)


# ------------------------------------------------------------------------------------ parity with torch

torch_required = pytest.mark.parity


@torch_required
@pytest.mark.parametrize("antialias", [False, True])
@pytest.mark.parametrize("shape", [(37, 37, 16, 16), (5, 7, 9, 4), (16, 16, 37, 37)])
def test_bicubic_port_matches_torch_interpolate(antialias, shape):
  torch = pytest.importorskip("torch")
  h, w, oh, ow = shape
  x = np.random.default_rng(4).normal(size=(h, w, 6)).astype(np.float32)
  ref = torch.nn.functional.interpolate(torch.from_numpy(x).permute(2, 0, 1)[None], size=(oh, ow),
                                        mode="bicubic", align_corners=False, antialias=antialias)
  ref = ref[0].permute(1, 2, 0).numpy()
  got = dinov2_convert.torch_bicubic_resize(x, (oh, ow), antialias=antialias)
  np.testing.assert_allclose(got, ref, atol=2e-5, rtol=1e-5)
  if (h, w) == (37, 37) and not antialias:  # the pitfall: jax's cubic (a = -0.5) is not torch's
    jx = np.asarray(jax.image.resize(jnp.asarray(x), (oh, ow, 6), "cubic"))
    assert np.abs(jx - ref).max() > 1e-2


def _randomise(model, torch):
  g = torch.Generator().manual_seed(0)
  with torch.no_grad():
    for name, p in model.named_parameters():
      scale = 0.05 if p.ndim >= 2 and "embeddings" not in name else 0.5
      p.copy_(torch.randn(p.shape, generator=g) * scale + (1.0 if name.endswith(("lambda1", "norm1.weight")) else 0))
  return model.eval()


@pytest.fixture(scope="module")
def hf_models(tmp_path_factory):
  torch = pytest.importorskip("torch")
  transformers = pytest.importorskip("transformers")
  out = {}
  kw = dict(hidden_size=384, num_hidden_layers=3, num_attention_heads=6, intermediate_size=1536,
            image_size=518, patch_size=14, layer_norm_eps=1e-6)
  for name, cls, cfg in [
      ("plain", transformers.Dinov2Model, transformers.Dinov2Config(**kw)),
      ("registers", transformers.Dinov2WithRegistersModel,
       transformers.Dinov2WithRegistersConfig(num_register_tokens=4, **kw))]:
    model = _randomise(cls(cfg), torch)
    d = tmp_path_factory.mktemp(name)
    model.save_pretrained(d)
    out[name] = (model, d / "model.safetensors")
  return torch, out


@torch_required
@pytest.mark.parametrize("variant", ["plain", "registers"])
def test_flax_dinov2_matches_transformers(hf_models, variant):
  torch, models = hf_models
  ref_model, path = models[variant]
  pixels = np.random.default_rng(5).normal(size=(2, 224, 224, 3)).astype(np.float32)
  with torch.no_grad():
    ref = ref_model(pixel_values=torch.from_numpy(pixels).permute(0, 3, 1, 2)).last_hidden_state.numpy()
  model = dinov2_convert.load_model(path, image_size=224)
  assert model.cfg.num_registers == (4 if variant == "registers" else 0)
  got = _cls(model, jnp.asarray(pixels))
  assert got.shape == ref.shape  # [2, 1 (+4) + 256, 384]
  np.testing.assert_allclose(got[:, 0], ref[:, 0], atol=2e-4, rtol=1e-4)  # the CLS embedding
  np.testing.assert_allclose(got, ref, atol=5e-4, rtol=1e-4)
  # With the wrong kernel for the position grid the outputs differ visibly: the test has power.
  cfg, params = dinov2_convert.convert(dinov2_convert.read_safetensors(path), image_size=224,
                                       register_variant=variant != "registers")
  assert np.abs(params[("pos_embed",)] - np.asarray(model.pos_embed[...])).max() > 1e-3


def test_non_finite_weights_are_refused_at_load(tmp_path):
  sd = _random_hf_checkpoint(np.random.default_rng(2))
  sd["encoder.layer.1.mlp.fc1.weight"][3, 5] = np.nan
  sd["encoder.layer.1.mlp.fc1.weight"][4, 0] = np.inf
  save_file(sd, str(tmp_path / "model.safetensors"))
  with pytest.raises(ValueError, match=r"model\.safetensors'?: DINOv2 weight 'encoder\.layer\.1\.mlp\.fc1\.weight' "
                                       r"holds 2 non-finite values \(NaN/inf\) of 4096"):
    dinov2_convert.load_model(tmp_path / "model.safetensors", image_size=28)


def test_bfloat16_compute_keeps_the_embeddings():
  """Dinov2Config(dtype="bfloat16") (the filter's fast path on a GPU) computes in bf16 with the same
  float32 parameters: its CLS embeddings agree with float32's (cosine > 0.999 per image) and the
  parameter tree is the same, so one weights file loads into either."""
  cfg32 = dinov2.Dinov2Config(num_layers=2, image_size=56)
  cfg16 = dinov2.Dinov2Config(num_layers=2, image_size=56, dtype="bfloat16")
  m32 = dinov2.Dinov2(cfg32, rngs=nnx.Rngs(0))
  graphdef16, _ = nnx.split(dinov2.Dinov2(cfg16, rngs=nnx.Rngs(1)))
  graphdef32, state = nnx.split(m32)
  images = np.random.default_rng(0).integers(0, 256, (4, 56, 56, 3), dtype=np.uint8)
  run = lambda g: np.asarray(jax.jit(dinov2.embed_fn, static_argnums=0)(g, state, jnp.asarray(images)))
  a, b = run(graphdef32), run(graphdef16)
  assert b.dtype == np.float32 and a.shape == b.shape == (4, 384)
  cos = (a * b).sum(-1) / np.linalg.norm(a, axis=-1) / np.linalg.norm(b, axis=-1)
  assert cos.min() > 0.999, cos
  assert not np.array_equal(a, b)  # it did compute in bf16


@pytest.mark.parametrize("impl", ["auto", "xla", None])
def test_attention_matches_numpy_softmax_attention(impl):
  """The DINOv2 attention through the shared attention path (layers.dot_product_attention: "auto" is
  cuDNN's on a GPU in 16 bits, XLA's here; None is JAX's own default) against a numpy reference of
  softmax(q k^T / sqrt(Dh)) v per head, from the module's own weights (float64)."""
  cfg = dinov2.Dinov2Config(hidden_size=64, num_heads=4, attention_impl=impl)
  attn = dinov2.Attention(cfg, nnx.Rngs(3))
  for i, lin in enumerate((attn.query, attn.key, attn.value, attn.out)):  # non-zero biases (nnx's are 0)
    lin.bias.value = jax.random.normal(jax.random.key(i), lin.bias.value.shape)
  x = np.random.default_rng(0).normal(size=(2, 11, 64)).astype(np.float32)
  got = np.asarray(attn(jnp.asarray(x)))
  w = lambda lin: (np.asarray(lin.kernel.value, np.float64), np.asarray(lin.bias.value, np.float64))  # noqa: E731
  proj = lambda lin, y: y @ w(lin)[0] + w(lin)[1]  # noqa: E731
  heads = lambda y: y.reshape(2, 11, 4, 16).transpose(0, 2, 1, 3)  # noqa: E731  [B, H, N, Dh]
  q, k, v = (heads(proj(lin, x.astype(np.float64))) for lin in (attn.query, attn.key, attn.value))
  s = q @ k.transpose(0, 1, 3, 2) / np.sqrt(16)
  p = np.exp(s - s.max(-1, keepdims=True))
  p /= p.sum(-1, keepdims=True)
  want = proj(attn.out, (p @ v).transpose(0, 2, 1, 3).reshape(2, 11, 64))
  np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)
  assert np.abs(want).max() > 0.1  # the reference is not trivially small
