"""bench/filter_phase.py: the filter's kept fraction per pivot phase and per direction, against a
brute-force count over the clips; its command refuses files of two different syntheses."""

import json
import pathlib
import sys

import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "bench"))
import filter_phase  # noqa: E402


def _synthetic(n=400, seed=0):
  r = np.random.default_rng(seed)
  episode = r.integers(0, 3, n)
  length = np.array([40, 55, 70])[episode]
  pivot = (r.uniform(0, 1, n) * length).astype(int)
  for e, L in zip(range(3), (40, 55, 70)):  # the largest pivot of each episode is L - 1 (phase = m / L)
    pivot[np.flatnonzero(episode == e)[0]] = L - 1
  direction = r.normal(size=(n, 3))
  direction /= np.linalg.norm(direction, axis=1, keepdims=True)
  similarity = r.uniform(0.8, 1.0, n) + 0.1 * pivot / length
  keep = similarity >= similarity.mean()
  return keep, similarity, episode, pivot, direction, length


def test_phase_table_matches_a_brute_force_count():
  keep, sim, episode, pivot, direction, length = _synthetic()
  out = filter_phase.phase_table(keep, sim, episode, pivot, direction, bins=4)
  assert (out["clips"], out["kept"]) == (len(keep), int(keep.sum()))
  for b, row in enumerate(out["phase"]):
    idx = [i for i in range(len(keep)) if b / 4 <= pivot[i] / length[i] < (b + 1) / 4 or (b == 3 and pivot[i] == length[i])]
    assert row["clips"] == len(idx)
    assert row["kept_fraction"] == round(float(np.mean([keep[i] for i in idx])), 3)
    assert row["similarity_mean"] == round(float(np.mean([sim[i] for i in idx])), 4)
  assert sum(r["clips"] for r in out["direction"]["y"]) == len(keep)
  psnr = 20 + sim  # any per-clip figure: its mean per bin, by brute force
  with_truth = filter_phase.phase_table(keep, sim, episode, pivot, direction, bins=4, truth={"true_terminal_psnr": psnr})
  idx = [i for i in range(len(keep)) if pivot[i] / length[i] < 0.25]
  assert with_truth["phase"][0]["true_terminal_psnr_mean"] == round(float(np.mean([psnr[i] for i in idx])), 3)
  lo, hi = out["direction"]["x"][3]["range"]
  idx = [i for i in range(len(keep)) if lo <= direction[i, 0] < hi]
  assert out["direction"]["x"][3]["clips"] == len(idx)
  assert out["direction"]["x"][3]["kept_fraction"] == round(float(np.mean([keep[i] for i in idx])), 3)


def test_command_reads_the_files_and_refuses_a_mismatch(tmp_path, capsys):
  keep, sim, episode, pivot, direction, _ = _synthetic()
  np.savez(tmp_path / "filter.npz", keep=keep, similarity=sim)
  np.savez(tmp_path / "plan.npz", episode=episode, pivot=pivot, direction=direction)
  files = ["--filter", str(tmp_path / "filter.npz"), "--plan", str(tmp_path / "plan.npz")]
  with pytest.raises(SystemExit):  # files alone do not say the run's continuation
    filter_phase.main(files)
  assert "--continuation" in capsys.readouterr().err
  got = filter_phase.main(files + ["--continuation", "-1"])
  assert json.loads(capsys.readouterr().out) == got and got["phase_of"] == "the pivots' range"
  # with the run's continuation c the demo is T = last pivot + 1 + c long: pivot 30 of a 40-step
  # episode's range (T = 40 + 10) is in the third quarter, not the fourth
  shifted = filter_phase.main(files + ["--continuation", "10"])
  capsys.readouterr()
  T = np.array([40, 55, 70])[episode] + 10
  assert [r["clips"] for r in shifted["phase"]] == [int(((4 * pivot) // T == b).sum()) for b in range(4)]
  np.savez(tmp_path / "short.npz", episode=episode[:10], pivot=pivot[:10], direction=direction[:10])
  with pytest.raises(SystemExit):
    filter_phase.main(["--filter", str(tmp_path / "filter.npz"), "--plan", str(tmp_path / "short.npz"),
                       "--continuation", "0"])
  assert "not the same synthesis" in capsys.readouterr().err


def test_demo_rows_and_the_per_demo_mean_threshold_match_a_loop():
  keep, sim, episode, pivot, direction, _ = _synthetic()
  sim = sim + 0.05 * (episode == 2)  # one demo's clips score higher: a shared mean keeps more of them
  keep = sim >= sim.mean()
  psnr = 20 + 10 * sim
  out = filter_phase.phase_table(keep, sim, episode, pivot, direction, truth={"true_terminal_psnr": psnr})
  by_demo = np.zeros(len(sim), bool)
  for e in range(3):
    idx = [i for i in range(len(sim)) if episode[i] == e]
    mean = sum(sim[i] for i in idx) / len(idx)
    for i in idx:
      by_demo[i] = sim[i] >= mean
    row = out["demo"][e]
    assert (row["demo"], row["clips"]) == (e, len(idx))
    assert row["kept_fraction"] == round(float(np.mean([keep[i] for i in idx])), 3)
    assert row["kept_fraction_demo_mean"] == round(float(np.mean([by_demo[i] for i in idx])), 3)
  assert out["demo"][2]["kept_fraction"] > out["demo"][2]["kept_fraction_demo_mean"]
  kept = out["kept_clips"]
  assert kept["shared threshold (keep)"]["clips"] == int(keep.sum())
  assert kept["demo mean threshold"]["clips"] == int(by_demo.sum())
  assert kept["demo mean threshold"]["true_terminal_psnr_mean"] == round(float(psnr[by_demo].mean()), 3)


def test_truly_divergent_counts_of_each_rule(tmp_path, capsys):
  keep, sim, episode, pivot, direction, _ = _synthetic()
  psnr = 15 + 10 * sim
  np.savez(tmp_path / "filter.npz", keep=keep, similarity=sim, true_terminal_psnr=psnr)
  np.savez(tmp_path / "plan.npz", episode=episode, pivot=pivot, direction=direction)
  files = ["--filter", str(tmp_path / "filter.npz"), "--plan", str(tmp_path / "plan.npz"), "--continuation", "-1"]
  assert "truly_divergent" not in filter_phase.main(files)  # no filter.json: no threshold known
  (tmp_path / "filter.json").write_text(json.dumps({"ground_truth": {"divergence_psnr": 24.0}}))
  out = filter_phase.main(files)
  capsys.readouterr()
  bad = [i for i in range(len(sim)) if psnr[i] < 24.0]
  assert out["truly_divergent"] == len(bad) > 0
  assert out["kept_clips"]["shared threshold (keep)"]["truly_divergent"] == sum(bool(keep[i]) for i in bad)
  means = {e: np.mean([sim[i] for i in range(len(sim)) if episode[i] == e]) for e in range(3)}
  assert out["kept_clips"]["demo mean threshold"]["truly_divergent"] == sum(sim[i] >= means[episode[i]] for i in bad)
