"""paper.py (the paper's reported numbers as data) against docs/paper_numbers.md, transcribed separately
from the paper, and the references the report takes from it."""

import pathlib
import re

import pytest

from wmdagger_jax import paper

DOC = (pathlib.Path(__file__).resolve().parents[1] / "docs" / "paper_numbers.md").read_text()


def _numbers(after: str) -> list[float]:
  """The slash-separated numbers that follow `after` in the doc (e.g. 'BC 6.7/20.0/...')."""
  m = re.search(re.escape(after) + r"\s*([\d./]+\d)", DOC)
  assert m, after
  return [float(v) for v in m.group(1).split("/")]


def test_push_demos_and_samples_equal_the_doc():
  shots = [1, 3, 5, 10, 20]
  for method, name in (("bc", "BC"), ("dmd", "DMD"), ("wm_dagger", "WM-DAgger")):
    assert [paper.PUSH_DEMOS[method][s] for s in shots] == _numbers(f"{name} ")
  samples = re.search(r"samples ([\d/]+) → ([\d./]+\d)", DOC)
  xs, ys = ([float(v) for v in g.split("/")] for g in samples.groups())
  assert {int(x): y for x, y in zip(xs, ys)} == paper.PUSH_SAMPLES["wm_dagger"]


def test_ablations_objects_and_tasks_equal_the_doc():
  for key, text in (("wm_dagger", "full"), ("wm_dagger_no_play", "w/o play data"),
                    ("wm_dagger_no_filter", "w/o filter"), ("wm_dagger_no_dir", "w/o direction constraint")):
    assert paper.PUSH_ABLATIONS[key] == float(re.search(re.escape(text) + r" ([\d.]+\d)", DOC).group(1))
  objs = ["O1", "O2", "O3", "O4", "O5"]
  line = DOC[DOC.index("Pick-and-place"):]
  for method, name in (("bc", "BC"), ("dmd", "DMD"), ("wm_dagger", "WM-DAgger")):
    got = [float(v) for v in re.search(name + r" ([\d./]+\d)", line).group(1).split("/")]
    assert [paper.PICK_PLACE_OBJECTS[method][o] for o in objs] == got
  for table, task in ((paper.INSERT, "Ballot insertion"), (paper.FOLD, "Towel folding")):
    seg = DOC[DOC.index(task):]
    for method, name in (("bc", "BC"), ("dmd", "DMD"), ("wm_dagger", "WM-DAgger")):
      assert table[method] == float(re.search(name + r" ([\d.]+\d)", seg).group(1))


def test_reference_per_run_setting():
  ref, note = paper.reference("push", 5)
  assert ref == {"bc": 26.7, "dmd": 40.0, "wm_dagger": 93.3} and note == "push, 5 demos"
  ref, note = paper.reference("push", 20)  # the ablations are reported at 20 demos only
  assert ref["wm_dagger_no_filter"] == 66.7 and ref["bc"] == 30.0 and note == "push, 20 demos"
  ref, note = paper.reference("push", 7)  # no such row: the 20-demo one, said so
  assert ref["wm_dagger"] == 96.7 and note == "push, 20 demos"
  ref, note = paper.reference("pick_place", 5, "seen")
  assert ref["bc"] == round((13.3 + 13.3 + 6.7) / 3, 1) and ref["wm_dagger"] == round((83.3 + 90.0 + 80.0) / 3, 1)
  assert "20 demos" in note and "O1-O3" in note
  assert paper.reference("pick_place", 20, "unseen")[0]["dmd"] == round((6.8 + 16.7) / 2, 1)
  assert paper.reference("fold", 20)[0] == {"bc": 0.0, "dmd": 10.0, "wm_dagger": 46.7}
  assert paper.reference("stack", 20) == ({}, "")
  with pytest.raises(ValueError, match="objects='some'"):
    paper.reference("pick_place", 20, "some")


def test_sweep_reference_axes():
  demos, _ = paper.sweep_reference("demos", "push")
  assert demos["dmd"] == {1: 13.3, 3: 33.3, 5: 40.0, 10: 53.3, 20: 56.7}
  assert paper.sweep_reference("demos", "insert") == ({}, "")  # the paper's shot table is push's only
  samples, note = paper.sweep_reference("samples", "push")
  assert samples == {"wm_dagger": {300: 46.7, 900: 63.3, 1500: 96.7, 3000: 96.7}} and "20 demos" in note
  tasks, _ = paper.sweep_reference("task", "push")
  assert tasks["wm_dagger"] == {"push": 96.7, "pick_place": 84.4, "pick_place_unseen": 70.0, "insert": 73.3,
                                "fold": 46.7}
  assert tasks["bc"]["pick_place_unseen"] == round((0.0 + 10.0) / 2, 1)
