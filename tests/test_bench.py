"""bench.py: its model sizes mirror the configs' (the GPU image runs it without ml_collections); its
commands print their figures."""

import json

import pytest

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


def test_bench_policy_command_prints_its_figures(capsys):
  """`python -m wmdagger_jax.bench policy` (one command per figure), at CPU sizes: one JSON line with
  the figures the docstring names."""
  res = bench.main(["policy", "--config", "push:tiny", "--batch", "4"])
  line = [l for l in capsys.readouterr().out.splitlines() if l.startswith("{")][0]
  got = json.loads(line)
  assert got["what"] == "policy" and got["batch"] == 4 and got["latency_ms_p50"] > 0
  assert got["latency_ms_p99"] >= got["latency_ms_p50"] and got["chunks_per_s"] > 0 and res[0]["horizon"] == 16
  assert bench.COMMANDS == ("world_model", "synthesis", "sim", "policy", "dinov2")


@pytest.mark.slow
def test_bench_sim_dinov2_synthesis_commands_run(capsys):
  """The other benchmark commands at CPU sizes (MJX and ViT-S compiles: slow on a CPU)."""
  sim = bench.main(["sim", "--envs", "2", "--steps", "3", "--image", "16"])[0]
  assert sim["env_steps_per_s"] > 0 and sim["envs"] == 2
  dino = bench.main(["dinov2", "--batch", "2", "--dtype", "float32", "bfloat16"])
  assert [d["dtype"] for d in dino] == ["float32", "bfloat16"] and all(d["images_per_s"] > 0 for d in dino)
  out = bench.main(["synthesis", "--config", "push:tiny", "--num_clips", "8"])
  assert out and json.dumps(out)
