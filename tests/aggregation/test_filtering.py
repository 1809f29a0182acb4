"""Consistency filter: threshold logic by hand, similarities vs numpy, encoders, precision/recall."""

import jax
import ml_collections
import numpy as np
import pytest

from wmdagger_jax.aggregation import filtering

SIMS = np.array([0.1, 0.5, 0.9, 0.3])


@pytest.mark.parametrize("mode,kw,expected_thr,expected_keep", [
    ("mean", {}, 0.45, [0, 1, 1, 0]),
    ("quantile", {"quantile": 0.5}, 0.4, [0, 1, 1, 0]),   # median of 0.1, 0.3, 0.5, 0.9
    ("quantile", {"quantile": 0.0}, 0.1, [1, 1, 1, 1]),
    ("quantile", {"quantile": 1.0}, 0.9, [0, 0, 1, 0]),
    ("fixed", {"value": 0.5}, 0.5, [0, 1, 1, 0]),           # >= keeps the tie
    ("fixed", {"value": 0.95}, 0.95, [0, 0, 0, 0]),
    ("none", {}, None, [1, 1, 1, 1]),
])
def test_threshold_modes_by_hand(mode, kw, expected_thr, expected_keep):
  keep, stats = filtering.filter_clips(SIMS, mode, **kw)
  np.testing.assert_array_equal(keep, np.array(expected_keep, bool))
  if expected_thr is None:
    assert stats["threshold"] is None
  else:
    assert stats["threshold"] == pytest.approx(expected_thr)
  assert stats["num_kept"] == sum(expected_keep) and stats["num_clips"] == 4
  assert stats["similarity_mean"] == pytest.approx(0.45)


def test_threshold_errors():
  with pytest.raises(ValueError, match="filter.threshold"):
    filtering.filter_clips(SIMS, "median")
  with pytest.raises(ValueError, match="empty"):
    filtering.filter_clips(np.zeros(0), "mean")
  with pytest.raises(ValueError, match="filter.quantile"):
    filtering.filter_clips(SIMS, "quantile", quantile=1.5)


def test_cosine_similarity_vs_numpy():
  rng = np.random.default_rng(0)
  a, b = rng.normal(size=(50, 7)), rng.normal(size=(50, 7))
  ref = [np.dot(x, y) / np.linalg.norm(x) / np.linalg.norm(y) for x, y in zip(a, b)]
  np.testing.assert_allclose(np.asarray(filtering.cosine_similarity(a, b)), ref, atol=1e-5)


def test_pixel_encoder_is_correlation_of_downsampled_images():
  rng = np.random.default_rng(1)
  img = rng.integers(0, 200, (3, 32, 32, 3), dtype=np.uint8)
  enc = filtering.pixels_encoder()
  brighter = np.clip(img.astype(int) * 1 + 40, 0, 255).astype(np.uint8)  # affine in intensity
  s = filtering.similarities(enc, brighter, img, batch_size=2)
  np.testing.assert_allclose(s, 1.0, atol=1e-4)  # centring + unit norm: brightness-invariant
  other = rng.integers(0, 256, (3, 32, 32, 3), dtype=np.uint8)
  assert np.all(filtering.similarities(enc, other, img, batch_size=2) < 0.5)
  # Reference: 2x2 box means to 16x16, centred, unit norm.
  def ref_embed(x):
    x = x.astype(np.float64) / 255.0
    x = x.reshape(x.shape[0], 16, 2, 16, 2, 3).mean(axis=(2, 4)).reshape(x.shape[0], -1)
    x = x - x.mean(-1, keepdims=True)
    return x / np.linalg.norm(x, axis=-1, keepdims=True)
  np.testing.assert_allclose(np.asarray(filtering.pixel_embed(img)), ref_embed(img), atol=1e-5)


def test_embed_all_pads_last_batch_like_one_call():
  rng = np.random.default_rng(2)
  img = rng.integers(0, 256, (7, 16, 16, 3), dtype=np.uint8)
  enc = filtering.pixels_encoder()
  np.testing.assert_allclose(filtering.embed_all(enc, img, 3), np.asarray(enc.embed(img)), atol=1e-6)


def test_resolve_encoder():
  cfg = lambda **kw: ml_collections.ConfigDict(dict(dict(encoder="auto", dinov2_weights="", fallback="pixels"), **kw))  # noqa: E731
  assert filtering.resolve_encoder(cfg()) == "pixels"
  assert filtering.resolve_encoder(cfg(fallback="tokenizer")) == "tokenizer"
  assert filtering.resolve_encoder(cfg(dinov2_weights="/x/model.safetensors")) == "dinov2"
  assert filtering.resolve_encoder(cfg(encoder="pixels", dinov2_weights="/x")) == "pixels"
  with pytest.raises(ValueError, match="dinov2_weights"):
    filtering.resolve_encoder(cfg(encoder="dinov2"))
  with pytest.raises(FileNotFoundError, match="does not exist"):
    filtering.make_encoder("dinov2", dinov2_weights="/nonexistent/model.safetensors")


@pytest.mark.slow  # building the VAE takes ~30 s on a loaded 2-core machine
def test_tokenizer_encoder_flattens_world_model_latents():
  from wmdagger_jax import config as wm_config
  from wmdagger_jax.models import tokenizer as tok
  from wmdagger_jax.models import world_model as wm_lib
  c = wm_config.base_config(variant="tiny")
  spec = wm_lib.WorldModelSpec.from_config(c, image_size=(16, 16))
  wm = wm_lib.WorldModel(spec, tok.LatentStats.identity(spec.tokenizer.latent_channels), np.ones(7))
  from flax import nnx
  vae_params = jax.jit(lambda: nnx.state(tok.VAE(spec.tokenizer, rngs=nnx.Rngs(0)), nnx.Param))()
  img = np.random.default_rng(3).integers(0, 256, (2, 16, 16, 3), dtype=np.uint8)
  enc = filtering.make_encoder("tokenizer", world_model=wm, vae_params=vae_params)
  got = np.asarray(enc.embed(img))
  ref = np.asarray(jax.jit(wm.encode)(vae_params, jax.numpy.asarray(img))).reshape(2, -1)
  assert got.shape == (2, 4 * 4 * spec.tokenizer.latent_channels)
  np.testing.assert_allclose(got, ref, atol=1e-5)


def test_precision_recall_by_hand():
  reject = np.array([1, 1, 0, 0, 1, 0], bool)
  bad = np.array([1, 0, 1, 0, 1, 0], bool)
  pr = filtering.precision_recall(reject, bad)
  assert (pr["tp"], pr["fp"], pr["fn"]) == (2, 1, 1)
  assert pr["precision"] == pytest.approx(2 / 3) and pr["recall"] == pytest.approx(2 / 3)
  assert filtering.precision_recall(np.zeros(3, bool), np.zeros(3, bool))["precision"] is None


def test_non_finite_similarities_are_refused():
  with pytest.raises(ValueError, match=r"2 of 4 similarities are not finite"):
    filtering.filter_clips(np.array([0.1, np.nan, 0.5, np.inf]), "mean")


def test_filter_stops_on_nan_similarities_and_on_too_few_kept(tmp_path, monkeypatch):
  """The filter (aggregation/virtual.py run_filter), on a synthetic run (6 clips): a NaN similarity, or a filter keeping fewer clips than
  filter.min_kept_fraction, stops it naming the counts instead of producing a WM-DAgger equal to BC."""
  from policy_cases import make_synthetic_run, tiny_config

  from wmdagger_jax import pipeline
  from wmdagger_jax.aggregation import virtual
  demos = make_synthetic_run(tmp_path, markers=False)[0]
  cfg = tiny_config()
  cfg.filter.update(encoder="pixels", candidates="pixels", divergence="absolute")
  cfg.synthesis.update(continuation_steps=3, shard_size=64)
  real_encoder = filtering.pixels_encoder
  run = lambda name: virtual.run_filter(cfg, demos, tmp_path / "synthesize", tmp_path / name, None)

  def poisoned(x, enc=real_encoder()):
    out = np.array(enc.embed(x))
    out[0] = np.nan
    return out
  monkeypatch.setattr(filtering, "pixels_encoder", lambda: filtering.Encoder("pixels", poisoned))
  (tmp_path / "f1").mkdir()
  with pytest.raises(pipeline.StageError, match=r"1 of 6 clips have a non-finite similarity \(NaN/inf\) under the "
                                                r"'pixels' encoder"):
    run("f1")
  monkeypatch.setattr(filtering, "pixels_encoder", real_encoder)
  cfg.filter.update(threshold="fixed", value=2.0)  # above any cosine similarity: keeps nothing
  (tmp_path / "f2").mkdir()
  with pytest.raises(pipeline.StageError, match=r"kept 0 of 6 clips, fewer than filter\.min_kept_fraction=0\.01 x 6 = 1"):
    run("f2")
  cfg.filter.min_kept_fraction = 0.0  # the check off: an empty D_virtual, as asked
  (tmp_path / "f3").mkdir()
  assert run("f3")["num_kept"] == 0
  cfg.filter.update(threshold="mean", min_kept_fraction=0.01)
  (tmp_path / "f4").mkdir()
  assert run("f4")["num_kept"] == 3


def test_phase_groups_and_grouped_thresholds_against_brute_force():
  """filter.groups='phase': each clip's bin is floor(bins m / T); the threshold of the mode is each
  bin's own (a loop over the bins with numpy's mean / quantile), and the statistics say so."""
  r = np.random.default_rng(3)
  T = r.integers(20, 90, 300)
  m = (r.uniform(0, 1, 300) * T).astype(int)
  g = filtering.phase_groups(m, T, 4)
  np.testing.assert_array_equal(g, [int(np.floor(4 * a / b)) for a, b in zip(m, T)])
  assert set(g) <= {0, 1, 2, 3}
  sim = r.uniform(0.8, 1.0, 300) + 0.05 * g  # later phases score higher, as the approach did on push
  for mode, kw, ref in [("mean", {}, np.mean), ("quantile", {"quantile": 0.1}, lambda x: np.quantile(x, 0.1))]:
    keep, st = filtering.filter_clips(sim, mode, groups=g, **kw)
    for b in range(4):
      sel = g == b
      np.testing.assert_array_equal(keep[sel], sim[sel] >= ref(sim[sel]))
      assert st["groups"][str(b)]["threshold"] == pytest.approx(ref(sim[sel]))
      assert st["groups"][str(b)]["num_kept"] == int((sim[sel] >= ref(sim[sel])).sum())
    assert st["threshold"] is None and st["num_kept"] == int(keep.sum())
  shared, _ = filtering.filter_clips(sim, "mean")
  grouped, _ = filtering.filter_clips(sim, "mean", groups=g)
  assert shared[g == 0].mean() < grouped[g == 0].mean()  # the shared threshold starves the low-scoring phase
  keep, st = filtering.filter_clips(sim, "none", groups=g)
  assert keep.all() and st["groups"]["0"]["threshold"] is None


def test_phase_groups_refuse_bad_input():
  with pytest.raises(ValueError, match="filter.phase_bins=0"):
    filtering.phase_groups([1], [10], 0)
  with pytest.raises(ValueError, match=r"1 clips pivot outside their demo \(clip 1: pivot 10, demo length 10\)"):
    filtering.phase_groups([3, 10], [10, 10], 4)
  with pytest.raises(ValueError, match="one entry per similarity"):
    filtering.filter_clips(SIMS, "mean", groups=[0, 1])


def test_run_filter_groups_by_phase(tmp_path):
  """run_filter with filter.groups='phase' keeps, per phase bin of the plan's pivots, the clips at or
  above that bin's mean similarity (the similarities it wrote to filter.npz)."""
  from policy_cases import make_synthetic_run, tiny_config

  from wmdagger_jax.aggregation import corrective, synthesis, virtual
  demos = make_synthetic_run(tmp_path, markers=False)[0]
  cfg = tiny_config()
  cfg.filter.update(encoder="pixels", candidates="pixels", divergence="absolute", groups="phase", phase_bins=2,
                    min_kept_fraction=0.0)
  cfg.synthesis.update(continuation_steps=3, shard_size=64)
  summary = virtual.run_filter(cfg, demos, tmp_path / "synthesize", tmp_path / "f", None)
  scores = np.load(tmp_path / "f" / "filter.npz")
  plan = corrective.Plan.load(tmp_path / "synthesize" / synthesis.PLAN_FILE)
  g = np.array([2 * m // len(demos[e]["action"]) for e, m in zip(plan.episode, plan.pivot)])
  sim = scores["similarity"]
  expect = np.array([sim[i] >= sim[g == g[i]].mean() for i in range(len(sim))])
  np.testing.assert_array_equal(scores["keep"], expect)
  assert summary["num_kept"] == int(expect.sum()) and set(summary["groups"]) == {"0", "1"}  # both halves planned
