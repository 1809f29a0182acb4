"""Sweeps (sweep.py): a cell's config is its base config, the overrides and the swept key. The tasks
sweep builds each task from that task's own config (issue 20: it ran pick_place, insert and fold
with push's name and episode length)."""

import pytest

from wmdagger_jax import config as wm_config
from wmdagger_jax import configs as wm_configs
from wmdagger_jax import sweep
from wmdagger_jax.sim import tasks as sim_tasks


def _swept_keys(sw) -> set:
  return {sw.key, *wm_config.flatten(sw.get("overrides", {}))}


@pytest.mark.parametrize("variant", wm_configs.VARIANTS)
def test_a_task_cell_is_that_tasks_own_config_but_for_the_swept_keys(variant):
  sw = wm_configs.load(f"sweeps/tasks:{variant}", sweep=True)
  assert set(sw.points) == set(sim_tasks.TASKS) | {"pick_place_unseen"}
  for task in sim_tasks.TASKS:
    cell = wm_config.flatten(sweep.cell_config(sw, task))
    own = wm_config.flatten(wm_configs.load(f"{task}:{variant}"))
    differ = {k for k in own if cell[k] != own[k]}
    assert differ <= _swept_keys(sw), (task, {k: (own[k], cell[k]) for k in differ - _swept_keys(sw)})
    assert cell["name"] == task and cell["sim.max_episode_steps"] == own["sim.max_episode_steps"]
    assert cell["eval.methods"] == sw.overrides.eval.methods
  # the episode lengths the bug replaced by push's (gpu 150 against 120)
  if variant == "gpu":
    assert wm_config.flatten(sweep.cell_config(sw, "insert"))["sim.max_episode_steps"] == 150


@pytest.mark.parametrize("name", [s for s in wm_configs.SWEEPS if s != "sweeps/tasks"])
def test_other_sweeps_start_every_cell_from_their_base(name):
  for variant in wm_configs.VARIANTS:
    sw = wm_configs.load(f"{name}:{variant}", sweep=True)
    base = wm_config.flatten(sweep.base_config(sw))
    for point in sw.points:
      cell = wm_config.flatten(sweep.cell_config(sw, point))
      assert {k for k in base if cell[k] != base[k]} <= _swept_keys(sw)
      assert cell[sw.key] == point


@pytest.mark.parametrize("variant", wm_configs.VARIANTS)
def test_the_unseen_objects_cell_shares_all_but_the_evaluation_with_pick_place(variant):
  """pick_place_unseen (the paper's unseen-object columns) is pick_place's cell with eval.objects=unseen:
  trained on the seen objects (every stage before evaluate has pick_place's fingerprint, so the sweep
  links them), evaluated on the unseen ones."""
  from wmdagger_jax import pipeline
  sw = wm_configs.load(f"sweeps/tasks:{variant}", sweep=True)
  seen, unseen = sweep.cell_config(sw, "pick_place"), sweep.cell_config(sw, "pick_place_unseen")
  a, b = wm_config.flatten(seen), wm_config.flatten(unseen)
  assert {k for k in a if a[k] != b[k]} == {"eval.objects"}
  assert (b["sim.objects"], b["eval.objects"], wm_config.eval_objects(unseen)) == ("seen", "unseen", "unseen")
  specs = pipeline.registered_stages()
  fa, fb = pipeline.fingerprints(seen, specs), pipeline.fingerprints(unseen, specs)
  assert {s for s in fa if fa[s] != fb[s]} == {"evaluate", "report"}


@pytest.mark.parametrize("jax_cache", [None, "/elsewhere/jax_cache"])
def test_cells_share_one_compilation_cache_unless_jax_has_one(tmp_path, monkeypatch, jax_cache):
  """Every cell runs with run.compilation_cache = <sweep>/compile_cache, the same directory for all;
  where JAX already has a cache directory (JAX_COMPILATION_CACHE_DIR, the tests' own) the cells keep it."""
  seen = []
  monkeypatch.setattr(sweep.parallel, "compilation_cache_dir", lambda: jax_cache)
  monkeypatch.setattr(sweep.pipeline, "run", lambda cfg, d, **kw: seen.append((d, cfg.run.compilation_cache)) or {})
  sw = wm_configs.load("sweeps/push_samples:tiny", sweep=True)
  sweep.run_sweep(sw, tmp_path, echo=lambda m: None)
  assert [d for d, _ in seen] == [sweep.cell_dir(tmp_path, sw.axis, p) for p in sw.points]
  expected = "" if jax_cache else str(tmp_path.resolve() / "compile_cache")
  assert {c for _, c in seen} == {expected}


def test_command_line_overrides_hold_in_every_cell_and_the_swept_key_is_refused():
  """`--config.KEY=VALUE` on the sweep's command line: typed as the run command types it, set in every
  cell and the base run beside the sweep's own overrides, the swept key left to the points; the swept key,
  a point's own setting, an unknown key and a bad value are refused in one line."""
  from wmdagger_jax import cli
  args = ["--sweep", "sweeps/push_demos:tiny", "--config.world_model.condition=plucker",
          "--config.world_model.reproject_condition", "--config.policy.steps=77"]
  sw, workdir, _, points, report_only = sweep.parse_sweep_args(args)
  assert points is None and report_only is False
  assert workdir is None
  for point in sw.points:
    cell = wm_config.flatten(sweep.cell_config(sw, point))
    assert cell["world_model.condition"] == "plucker" and cell["world_model.reproject_condition"] is True
    assert cell["policy.steps"] == 77 and cell["data.num_demos"] == point
    assert cell["eval.methods"] == "bc,wm_dagger"  # the sweep file's own override kept
  base = wm_config.flatten(sweep.with_overrides(sweep.base_config(sw), wm_config.flatten(sw.overrides)))
  assert base["policy.steps"] == 77
  with pytest.raises(cli.UsageError, match="sets data.num_demos itself"):
    sweep.parse_sweep_args(["--sweep", "sweeps/push_demos:tiny", "--config.data.num_demos=3"])
  with pytest.raises(cli.UsageError, match="sets eval.objects itself"):
    sweep.parse_sweep_args(["--sweep", "sweeps/tasks:tiny", "--config.eval.objects=seen"])
  with pytest.raises(cli.UsageError, match="did you mean policy.steps"):
    sweep.parse_sweep_args(["--sweep", "sweeps/push_demos:tiny", "--config.policy.stepz=3"])
  with pytest.raises(cli.UsageError, match="expected an integer|expected int"):
    sweep.parse_sweep_args(["--sweep", "sweeps/push_demos:tiny", "--config.policy.steps=many"])


def test_the_space_form_of_an_override_reads_as_the_run_command_reads_it():
  """`--config.KEY VALUE` (absl's other form): the same cells as `--config.KEY=VALUE`, and the same base
  values as `python -m wmdagger_jax.train` gives the same flags; after a boolean key the next word is not
  its value (a bare boolean flag means true), as train refuses it."""
  from wmdagger_jax import cli
  flags_eq = ["--config.policy.steps=77", "--config.world_model.condition=plucker", "--config.world_model.reproject_condition"]
  flags_sp = ["--config.policy.steps", "77", "--config.world_model.condition", "plucker", "--config.world_model.reproject_condition"]
  sw_eq = sweep.parse_sweep_args(["--sweep", "sweeps/push_demos:tiny", *flags_eq]).sweep
  sw_sp = sweep.parse_sweep_args(["--sweep", "sweeps/push_demos:tiny", *flags_sp, "--workdir", "w"]).sweep
  assert wm_config.flatten(sw_sp.overrides) == wm_config.flatten(sw_eq.overrides)
  run = wm_config.flatten(cli.parse_run_args(["--config", "push:tiny", *flags_sp]).config)
  for key, value in wm_config.flatten(sw_sp.overrides).items():
    if key != "eval.methods":  # the sweep file's own override
      assert run[key] == value, key
  with pytest.raises(cli.UsageError, match="unexpected argument 'yes'"):
    sweep.parse_sweep_args(["--sweep", "sweeps/push_demos:tiny", "--config.world_model.reproject_condition", "yes"])
  with pytest.raises(cli.UsageError, match="unexpected argument 'yes'"):
    cli.parse_run_args(["--config", "push:tiny", "--config.world_model.reproject_condition", "yes"])


# ----------------------------------------------------------------------------------------------------
# Cells run apart (--points) and assembled later (--report-only)


def _evaluated_run(d, cfg, wins: dict, n: int = 8):
  """d as the pipeline leaves an evaluated run of cfg: evaluate's completion record (the fingerprint cfg
  gives it), evaluate/results.json with `wins[m]` of n episodes solved, and the report stage's report.json."""
  import json
  from wmdagger_jax import pipeline, rundir, workdir
  from wmdagger_jax import report as wm_report
  specs = pipeline.registered_stages()
  fps = pipeline.fingerprints(cfg, specs)
  workdir.write_json(d / "evaluate" / pipeline.MARKER, {
      "stage": "evaluate", "fingerprint": fps["evaluate"], "seed": cfg.seed,
      "config": pipeline._section_values(cfg, specs["evaluate"]), "dep_fingerprints": {"policy": fps["policy"]}})
  (d / "evaluate" / rundir.RESULTS_JSON).write_text(json.dumps({"num_episodes": n, "seed": cfg.eval.seed, "methods": {
      m: {"success": [i < wins[m] for i in range(n)], "length": [10] * n} for m in cfg.eval.methods.split(",")}}))
  rep = wm_report.build_report(cfg, d, d / "report")
  wm_report.write_report(rep, d / "report")
  wm_report.copy_to_workdir(rep, d)


def _row(md: str, label: str) -> list[str]:
  line = next(ln for ln in md.splitlines() if ln.startswith(f"| {label} |"))
  return [c.strip() for c in line.split("|")[2:-1]]


def test_points_runs_only_the_cells_named_and_unknown_points_are_refused(tmp_path, monkeypatch):
  from wmdagger_jax import cli
  seen = []
  monkeypatch.setattr(sweep.pipeline, "run", lambda cfg, d, **kw: seen.append(d) or {})
  sw = wm_configs.load("sweeps/push_demos:tiny", sweep=True)
  assert sweep.select_points(sw, "5,1") == [1, 5]  # the sweep's order
  sweep.run_sweep(sw, tmp_path, points=[3], echo=lambda m: None)
  assert seen == [sweep.cell_dir(tmp_path, "demos", 3)]
  args = sweep.parse_sweep_args(["--sweep", "sweeps/tasks:tiny", "--points", "insert,fold"])
  assert args.points == [p for p in args.sweep.points if p in ("insert", "fold")] and len(args.points) == 2
  with pytest.raises(cli.UsageError, match=r"unknown point\(s\) 2; the sweep's demos points are 1, 3, 5"):
    sweep.parse_sweep_args(["--sweep", "sweeps/push_demos:tiny", "--points=1,2"])
  with pytest.raises(cli.UsageError, match="drop --points"):
    sweep.parse_sweep_args(["--sweep", "sweeps/push_demos:tiny", "--points=1", "--report-only"])


def test_report_only_assembles_the_cells_run_elsewhere_and_marks_the_rest_not_run(tmp_path):
  """Cells 1 and 5 of the tiny demos sweep, evaluated apart (as copies of runs made on other machines):
  the table has their Wilson intervals, cell 3 reads "not run", and the report's methods are cell 5's,
  the cell whose config is the base run's (push tiny has 5 demos)."""
  from wmdagger_jax import stats
  sw = wm_configs.load("sweeps/push_demos:tiny", sweep=True)
  assert sweep.base_config(sw).data.num_demos == 5
  for point, wins in ((1, {"bc": 2, "wm_dagger": 6}), (5, {"bc": 4, "wm_dagger": 7})):
    _evaluated_run(sweep.cell_dir(tmp_path, "demos", point), sweep.cell_config(sw, point), wins)
  msgs = []
  rep = sweep.write_sweep_report(sw, tmp_path, echo=msgs.append)
  assert rep is not None and "not run: 3" in msgs[-1]
  assert rep["methods"]["wm_dagger"]["successes"] == 7 and rep["sweep_points"] == {"demos": [1, 3, 5]}
  md = (tmp_path / "report.md").read_text()
  md = md[md.index("**Success (%) vs"):]  # the sweep's table
  # the paper's 10 and 20 shots are columns too, blank: the tiny sweep does not plan them
  assert _row(md, "Method") == ["1-shot", "3-shot", "5-shot", "10-shot", "20-shot"]
  lo, hi = stats.wilson_interval(6, 8)
  assert _row(md, "Standard BC") == ["25.0 " + f"[{100 * stats.wilson_interval(2, 8)[0]:.1f}, "
                                         f"{100 * stats.wilson_interval(2, 8)[1]:.1f}]", "not run",
                                         "50.0 " + f"[{100 * stats.wilson_interval(4, 8)[0]:.1f}, "
                                         f"{100 * stats.wilson_interval(4, 8)[1]:.1f}]", "", ""]
  assert _row(md, "WM-DAgger (ours)")[0] == f"75.0 [{100 * lo:.1f}, {100 * hi:.1f}]"


def test_a_cell_linked_whole_from_the_base_run_is_in_the_table(tmp_path):
  """The base config's cell, when WORKDIR holds the base run, is every stage linked (the sweep skips it
  all, so the cell gets no report.json of its own): its column holds the base run's evaluation, not
  "not run" (the twenty-ninth session's tiny sweep read "not run" there)."""
  from wmdagger_jax import rundir, stats
  sw = wm_configs.load("sweeps/push_demos:tiny", sweep=True)
  _evaluated_run(tmp_path, sweep.base_config(sw), {"bc": 3, "wm_dagger": 5})
  cell = sweep.cell_dir(tmp_path, "demos", 5)
  assert rundir.link_matching_stages(sweep.cell_config(sw, 5), [tmp_path], cell) == ["evaluate"]  # (no other stage here)
  assert not (cell / "report.json").exists()
  _evaluated_run(sweep.cell_dir(tmp_path, "demos", 1), sweep.cell_config(sw, 1), {"bc": 1, "wm_dagger": 2})
  sweep.write_sweep_report(sw, tmp_path, echo=lambda m: None)
  md = (tmp_path / "report.md").read_text()
  md = md[md.index("**Success (%) vs"):]
  lo, hi = stats.wilson_interval(5, 8)
  assert _row(md, "WM-DAgger (ours)")[:3] == [f"{100 * 2 / 8:.1f} [{100 * stats.wilson_interval(2, 8)[0]:.1f}, "
                                              f"{100 * stats.wilson_interval(2, 8)[1]:.1f}]", "not run",
                                              f"62.5 [{100 * lo:.1f}, {100 * hi:.1f}]"]


def test_only_the_main_process_of_a_multi_host_job_writes_the_tables(tmp_path, monkeypatch):
  sw = wm_configs.load("sweeps/push_demos:tiny", sweep=True)
  _evaluated_run(sweep.cell_dir(tmp_path, "demos", 5), sweep.cell_config(sw, 5), {"bc": 4, "wm_dagger": 7})
  monkeypatch.setattr(sweep.parallel, "is_main_process", lambda: False)
  rep = sweep.write_sweep_report(sw, tmp_path, echo=lambda m: None)
  assert rep["methods"]["wm_dagger"]["successes"] == 7 and rep["sweep_points"] == {"demos": [1, 3, 5]}
  assert not (tmp_path / "report.json").exists() and not (tmp_path / "report").exists()
  monkeypatch.setattr(sweep.parallel, "is_main_process", lambda: True)
  assert sweep.write_sweep_report(sw, tmp_path, echo=lambda m: None) == rep
  assert (tmp_path / "report.json").exists()


def test_report_only_refuses_a_cell_of_another_config_before_writing(tmp_path):
  sw = wm_configs.load("sweeps/push_demos:tiny", sweep=True)
  _evaluated_run(sweep.cell_dir(tmp_path, "demos", 5), sweep.cell_config(sw, 5), {"bc": 4, "wm_dagger": 7})
  other = sweep.with_overrides(sweep.cell_config(sw, 1), {"eval.num_episodes": 99})
  _evaluated_run(sweep.cell_dir(tmp_path, "demos", 1), other, {"bc": 1, "wm_dagger": 2})
  stray = sweep.cell_dir(tmp_path, "demos", 3)
  stray.mkdir(parents=True)
  (stray / "report.json").write_text("{}")
  with pytest.raises(sweep.pipeline.StageError) as e:
    sweep.write_sweep_report(sw, tmp_path, echo=lambda m: None)
  assert "2 cell(s)" in str(e.value) and "eval.num_episodes: 99 -> " in str(e.value)
  assert "no completed evaluate stage" in str(e.value)
  assert not (tmp_path / "report.json").exists()


def test_the_base_run_may_list_other_methods_but_not_other_settings(tmp_path, monkeypatch):
  """WORKDIR's own evaluated run is the report's base when it is the base config but for eval.methods
  (e.g. the whole main table); one of another config keeps its own report and no table is written."""
  sw = wm_configs.load("sweeps/push_demos:tiny", sweep=True)
  _evaluated_run(sweep.cell_dir(tmp_path, "demos", 1), sweep.cell_config(sw, 1), {"bc": 2, "wm_dagger": 6})
  base = sweep.with_overrides(sweep.base_config(sw), {"eval.methods": "bc,wm_dagger,oracle_wm"})
  _evaluated_run(tmp_path, base, {"bc": 3, "wm_dagger": 5, "oracle_wm": 8})
  rep = sweep.write_sweep_report(sw, tmp_path, echo=lambda m: None)
  assert set(rep["methods"]) == {"bc", "wm_dagger", "oracle_wm"}
  assert "not run" in (tmp_path / "report.md").read_text()
  # a stale cell beside the one a job runs: the job ends normally, the table is not rewritten
  stale = sweep.cell_dir(tmp_path, "demos", 3)
  _evaluated_run(stale, sweep.with_overrides(sweep.cell_config(sw, 3), {"eval.num_episodes": 99}), {"bc": 1, "wm_dagger": 1})
  before, msgs = (tmp_path / "report.json").read_text(), []
  monkeypatch.setattr(sweep.pipeline, "run", lambda cfg, d, **kw: {})
  sweep.run_sweep(sw, tmp_path, points=[1], echo=msgs.append)
  assert "tables not written" in msgs[-1] and "eval.num_episodes" in msgs[-1]
  assert (tmp_path / "report.json").read_text() == before
  elsewhere = tmp_path / "other"
  _evaluated_run(sweep.cell_dir(elsewhere, "demos", 1), sweep.cell_config(sw, 1), {"bc": 2, "wm_dagger": 6})
  _evaluated_run(elsewhere, sweep.with_overrides(sweep.base_config(sw), {"policy.steps": 777}), {"bc": 1, "wm_dagger": 1})
  before = (elsewhere / "report.json").read_text()
  msgs = []
  assert sweep.write_sweep_report(sw, elsewhere, echo=msgs.append) is None
  assert "policy.steps" in msgs[-1] and (elsewhere / "report.json").read_text() == before


def test_report_only_on_the_command_line(tmp_path, capsys):
  sw = wm_configs.load("sweeps/push_demos:tiny", sweep=True)
  argv = ["sweep", "--sweep", "sweeps/push_demos:tiny", "--workdir", str(tmp_path), "--report-only"]
  assert sweep.main(argv) == 1 and "tables not written" in capsys.readouterr().out  # nothing evaluated yet
  _evaluated_run(sweep.cell_dir(tmp_path, "demos", 5), sweep.cell_config(sw, 5), {"bc": 4, "wm_dagger": 7})
  assert sweep.main(argv) == 0 and (tmp_path / "report.md").exists()
