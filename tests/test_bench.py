"""bench.py: its model sizes mirror the configs' (the GPU image runs it without ml_collections)."""

from wmdagger_jax import bench
from wmdagger_jax import config as wm_config


def test_bench_sizes_mirror_config():
  for name in ("gpu", "tiny"):
    c = wm_config.base_config(variant=name)
    s = bench.SIZES[name]
    assert s["image_size"] == c.sim.image_size[0]
    for k in ("downsample", "latent_channels", "base_channels"):
      assert s[k] == c.tokenizer[k], k
    for k in ("patch_size", "hidden_size", "depth", "num_heads", "mlp_ratio", "dtype", "batch_size", "sample_steps"):
      assert s[k] == c.world_model[k], k
    assert (s["context_frames"], s["future_frames"]) == (c.data.context_frames, c.data.future_frames)
    assert (s["sample_batch"], s["deviation_steps"]) == (c.synthesis.batch_size, c.synthesis.deviation_steps)
