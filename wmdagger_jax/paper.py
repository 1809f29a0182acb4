"""The WM-DAgger paper's reported success rates (real robot, %), as data, so that the report can print
them beside the simulation's, labelled as the paper's (the same numbers, with their tables, are in
docs/paper_numbers.md). Nothing here is a result of this project.

  reference(task, num_demos, objects)  {method: %} for a run's main and ablation tables, and the setting
                                       they were reported in
  sweep_reference(axis, task, objects) {method: {x: %}} for a sweep's table, and the setting
"""

from __future__ import annotations

# Table 1, soft-bag pushing: success vs the number of expert demonstrations.
PUSH_DEMOS = {
    "bc": {1: 6.7, 3: 20.0, 5: 26.7, 10: 30.0, 20: 30.0},
    "dmd": {1: 13.3, 3: 33.3, 5: 40.0, 10: 53.3, 20: 56.7},
    "wm_dagger": {1: 73.3, 3: 86.7, 5: 93.3, 10: 93.3, 20: 96.7},
}
# Table 2, pushing with 20 demos: success vs the number of synthesised samples.
PUSH_SAMPLES = {"wm_dagger": {300: 46.7, 900: 63.3, 1500: 96.7, 3000: 96.7}}
# Table 3, pushing with 20 demos: the ablations (WM-DAgger in full beside them).
PUSH_ABLATIONS = {"wm_dagger": 96.7, "wm_dagger_no_play": 83.3, "wm_dagger_no_filter": 66.7, "wm_dagger_no_dir": 0.0}
# Table 4, pick-and-place (20 demos) per object: O1-O3 seen in the demos, O4-O5 unseen.
PICK_PLACE_OBJECTS = {
    "bc": {"O1": 13.3, "O2": 13.3, "O3": 6.7, "O4": 0.0, "O5": 10.0},
    "dmd": {"O1": 33.3, "O2": 36.7, "O3": 26.7, "O4": 6.8, "O5": 16.7},
    "wm_dagger": {"O1": 83.3, "O2": 90.0, "O3": 80.0, "O4": 63.3, "O5": 76.7},
}
OBJECT_SETS = {"seen": ("O1", "O2", "O3"), "unseen": ("O4", "O5"), "all": ("O1", "O2", "O3", "O4", "O5")}
# Tables 5 and 6, ballot insertion and towel folding (20 demos).
INSERT = {"bc": 13.3, "dmd": 26.7, "wm_dagger": 73.3}
FOLD = {"bc": 0.0, "dmd": 10.0, "wm_dagger": 46.7}
TASK_DEMOS = 20  # the demos per task of every table but Table 1


def _pick_place(objects: str) -> dict[str, float]:
  if objects not in OBJECT_SETS:
    raise ValueError(f"objects={objects!r}; expected one of {tuple(OBJECT_SETS)}")
  names = OBJECT_SETS[objects]
  return {m: round(sum(v[o] for o in names) / len(names), 1) for m, v in PICK_PLACE_OBJECTS.items()}


def _objects_note(objects: str) -> str:
  names = OBJECT_SETS[objects]
  return f"the mean over its {objects} objects {names[0]}-{names[-1]}" if len(names) > 1 else names[0]


def task_reference(task: str, objects: str = "seen") -> tuple[dict[str, float], str]:
  """The paper's BC / DMD / WM-DAgger success (%) on `task` at its 20 demos, and the setting in words;
  ({}, "") for a task the paper did not report."""
  if task == "push":
    return {m: v[TASK_DEMOS] for m, v in PUSH_DEMOS.items()}, f"push, {TASK_DEMOS} demos"
  if task == "pick_place":
    return _pick_place(objects), f"pick-and-place, {TASK_DEMOS} demos, {_objects_note(objects)}"
  if task == "insert":
    return dict(INSERT), f"insertion, {TASK_DEMOS} demos"
  if task == "fold":
    return dict(FOLD), f"folding, {TASK_DEMOS} demos"
  return {}, ""


def reference(task: str, num_demos: int | None, objects: str = "seen") -> tuple[dict[str, float], str]:
  """{method: %} the paper reports for a run of `task` with `num_demos` demos (the main methods and, on
  push, the ablations), and the setting they were reported in: on push the paper's shot count when it
  has that one (Table 1; its ablations are at 20 demos only), else every task's 20 demos."""
  if task == "push" and num_demos in PUSH_DEMOS["bc"] and num_demos != TASK_DEMOS:
    return {m: v[num_demos] for m, v in PUSH_DEMOS.items()}, f"push, {num_demos} demos"
  ref, note = task_reference(task, objects)
  if task == "push":
    ref.update(PUSH_ABLATIONS)
  return ref, note


def sweep_reference(axis: str, task: str, objects: str = "seen") -> tuple[dict[str, dict], str]:
  """{method: {x: %}} the paper reports along a sweep's axis ("demos" and "samples" on push, "task"),
  and the setting; ({}, "") where it reports none."""
  if axis == "demos" and task == "push":
    return {m: dict(v) for m, v in PUSH_DEMOS.items()}, "push"
  if axis == "samples" and task == "push":
    return {m: dict(v) for m, v in PUSH_SAMPLES.items()}, f"push, {TASK_DEMOS} demos"
  if axis == "task":  # the points of configs/sweeps/tasks.py (pick_place_unseen: evaluated on O4-O5)
    per_task = {t: task_reference(t, objects)[0] for t in ("push", "pick_place", "insert", "fold")}
    per_task["pick_place_unseen"] = _pick_place("unseen")
    out: dict[str, dict] = {}
    for t, ref in per_task.items():
      for m, v in ref.items():
        out.setdefault(m, {})[t] = v
    return out, (f"{TASK_DEMOS} demos per task; pick-and-place: {_objects_note(objects)}, pick_place_unseen: "
                 f"{_objects_note('unseen')}")
  return {}, ""
