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
def test_bench_sim_dinov2_synthesis_commands_run(capsys, tmp_path):
  """The other benchmark commands at CPU sizes (MJX and ViT-S compiles: slow on a CPU), the synthesis
  one with the simulator's replay and the reprojection, and the world model's train step with its profile."""
  sim = bench.main(["sim", "--envs", "2", "--steps", "3", "--image", "16"])[0]
  assert sim["env_steps_per_s"] > 0 and sim["envs"] == 2 and sim["ls_iterations"] == 8
  with pytest.raises(ValueError, match="at most 8 envs a jitted call"):  # refused before compiling (a CPU test)
    bench.bench_sim("push", 9, 3, 16)
  dino = bench.main(["dinov2", "--batch", "2", "--dtype", "float32", "bfloat16"])
  assert [d["dtype"] for d in dino] == ["float32", "bfloat16"] and all(d["images_per_s"] > 0 for d in dino)
  out = bench.main(["synthesis", "--config", "push:tiny", "--num_clips", "8", "--replay", "--reproject"])
  assert out and json.dumps(out) and out["replay_s"] > 0 and out["replay_batch"] == 8
  assert out["reproject_filled_frames_per_s"] > 0 and out["reproject_inpainted_and_filled_s"] > 0
  capsys.readouterr()
  bench.main(["world_model", "--size", "tiny", "--skip-sample", "--steps", "1", "--profile", str(tmp_path),
              "--profile-steps", "1"])
  prof = json.loads(next(l for l in capsys.readouterr().out.splitlines() if l.startswith("profile: "))[9:])
  assert prof["source"] == "host" and sum(prof["share"].values()) == pytest.approx(1.0) and prof["slowest"]


def test_bench_world_model_compares_attention_implementations(capsys, monkeypatch):
  """--attention-impl jax,xla times each in turn for --rounds rounds in one process ("jax" reaching the
  DiT as None, JAX's own default) and reports each one's median step and its ratio to the first; an
  unknown implementation is refused before anything is built. (bench_train is replaced by a recorder:
  each real call compiles a train step, about 10 s on a CPU.)"""
  calls = []
  fake_ms = {None: [30.0, 10.0, 20.0], "xla": [5.0, 9.0, 7.0]}

  def fake_train(size, steps, attention_impl, **kw):
    calls.append((size, steps, attention_impl, kw["image_size"]))
    return {"step_ms": fake_ms[attention_impl][sum(c[2] == attention_impl for c in calls) - 1]}

  monkeypatch.setattr(bench, "bench_train", fake_train)
  res = bench.main(["world_model", "--size", "tiny", "--skip-sample", "--steps", "3", "--image-size", "16",
                    "--attention-impl", "jax,xla", "--rounds", "3"])
  assert calls == [("tiny", 3, impl, 16) for _ in range(3) for impl in (None, "xla")]
  assert res["step_ms"] == {"jax": [30.0, 10.0, 20.0], "xla": [5.0, 9.0, 7.0]}
  assert res["median_step_ms"] == {"jax": 20.0, "xla": 7.0}
  assert res["ratio_to_jax"] == {"jax": 1.0, "xla": pytest.approx(0.35)}
  assert "round 2 xla: step_ms 7.0" in capsys.readouterr().out
  with pytest.raises(SystemExit):
    bench.main(["world_model", "--attention-impl", "jax,flash"])
  assert "expected one or more of jax, xla, cudnn, auto" in capsys.readouterr().err


def test_bench_world_model_with_the_reprojected_context(capsys):
  """--reproject-condition: the train step and the rollout of a world model whose condition holds the
  reprojected context (7 + C + 1 channels; the plain one's 7 are test_world_model's)."""
  warped = bench.main(["world_model", "--size", "tiny", "--steps", "1", "--image-size", "16", "--reproject-condition"])
  assert warped["train"]["cond_channels"] == 7 + bench.SIZES["tiny"]["latent_channels"] + 1
  assert warped["train"]["steps_per_s"] > 0 and warped["sample"]["frames_per_s"] > 0
