"""The collect stage end to end (slow): demos, play data, a video and collect.json."""

import json

import numpy as np
import pytest

from wmdagger_jax import configs, pipeline
from wmdagger_jax.data import episodes, rlds


@pytest.mark.slow
def test_collect_stage_writes_demos_play_and_video(tmp_path):
  c = configs.load("configs/push.py:tiny")
  c.sim.image_size = (32, 32)
  c.sim.num_envs = 4
  c.data.num_demos = 2
  c.data.play_steps = 40
  c.data.play_episode_steps = 20
  c.run.stages = "collect"
  pipeline.run(c, tmp_path)
  out = tmp_path / "collect"
  demos = rlds.read_episodes(str(out / "demos"))
  play = rlds.read_episodes(str(out / "play"))
  assert len(demos) == 2 and len(play) == 2
  for ep in demos + play:
    episodes.validate_episode(ep)
  assert all(ep["source"] == "expert" and ep["meta"]["success"] for ep in demos)
  assert all(len(ep["action"]) == 20 and ep["source"] == "play" for ep in play)
  assert "qpos" in demos[0]["sim_state"] and demos[0]["sim_state"]["qpos"].shape[0] == len(demos[0]["action"])
  summary = json.loads((out / "collect.json").read_text())
  assert summary["num_demos"] == 2 and summary["expert_success_rate"] > 0.5
  assert (out / "videos" / "demo_0.gif").exists()
  # play moves the gripper around: its poses span several centimetres
  assert np.ptp(play[0]["pose"][:, :3], axis=0).max() > 0.03
