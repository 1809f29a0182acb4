"""bench/reproject_check.py on a plane-scene run: its reprojection source scored against the saved
simulator frames by a plain numpy PSNR, above the copies of I_m, and its refusal of a plan that is not
the frames'."""

import json
import pathlib
import sys

import numpy as np
import pytest
from policy_cases import make_synthetic_run

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "bench"))
import reproject_check  # noqa: E402


def test_reproject_check_scores_the_reprojection_of_a_saved_run(tmp_path, capsys):
  demos, plan, true, noisy, _ = make_synthetic_run(tmp_path / "run")
  k = plan.actions.shape[1] // 2
  real = np.stack([demos[e]["image"][m] for e, m in zip(plan.episode, plan.pivot)])
  np.savez(tmp_path / "frames.npz", episode=plan.episode, real_pivot=real, frames_simulator=true[:, k:],
           frames_world_model=noisy[:, k:])
  assert reproject_check.main([str(tmp_path / "frames.npz"), str(tmp_path / "run/synthesize/plan.npz"),
                               str(tmp_path / "run")]) == 0
  out = json.loads(capsys.readouterr().out)
  assert out["clips"] == len(plan.episode) and out["recovery_frames"] == k and out["gripper_pixels"] == 0.0
  d = (noisy[:, k:].astype(np.float64) - true[:, k:]) ** 2
  ref = 10 * np.log10(255.0 ** 2 / d.mean(axis=(2, 3, 4)))
  assert out["world_model"]["psnr_mean"] == pytest.approx(ref.mean(), abs=1e-2)
  assert out["world_model"]["psnr_per_frame"] == pytest.approx(ref.mean(axis=0), abs=1e-2)
  assert out["reproject"]["psnr_mean"] > out["copy_pivot"]["psnr_mean"] + 1
  # the "world model" here is the truth +-20 grey levels: in the reprojection's holes it beats the inpainting,
  # and the seen table keeps the reprojection's exact pixels
  assert out["world_model"]["psnr_mean"] + 20 < out["reproject"]["psnr_mean"] < out["reproject_world_model"]["psnr_mean"]
  other = np.load(tmp_path / "run/synthesize/plan.npz")
  np.savez(tmp_path / "other.npz", **{**dict(other), "episode": other["episode"][::-1].copy()})
  with pytest.raises(SystemExit, match="another plan"):
    reproject_check.main([str(tmp_path / "frames.npz"), str(tmp_path / "other.npz"), str(tmp_path / "run")])
