"""Sweeps: one pipeline run per value of a config key, sharing every stage the value does not change.

  python -m wmdagger_jax.sweep --sweep sweeps/push_samples:tiny --workdir runs/push_tiny
  python -m wmdagger_jax.sweep --sweep sweeps/push_demos:gpu --config.world_model.condition=plucker \
      --config.world_model.reproject_condition=True   # every cell with these values (the sweep's overrides)

A sweep file's `get_config(variant)` returns {base (a packaged run-config name or a file), variant, axis
(a name: "demos", "samples", ...), key (dotted config key), points (tuple of values), overrides (a
nested dict like the run config, e.g. {"eval": {"methods": "bc,wm_dagger"}}, applied to every cell),
and optionally bases ({point: config name or file}: the config a point's cell starts from instead of
base, e.g. each task's own config in a sweep over sim.task) and settings ({point: a nested dict like
overrides}: set instead of `key = point` for that point, e.g. the tasks sweep's pick_place_unseen: sim.task=pick_place
with eval.objects=unseen)}. Cell v runs in
WORKDIR/sweeps/<axis>/<v>/ with its base config, the overrides and `key = v`. Before it runs, each stage
directory of the base run (WORKDIR) or of an earlier cell whose fingerprint equals the cell's is
linked into the cell, so the pipeline skips it: a samples sweep trains the tokenizer and the world
model once and re-runs synthesis, filter, policy and evaluation per cell; a cell equal to the base run
recomputes nothing. (A demos sweep re-runs everything per cell by design: the paper's k-shot world
model sees only those k demos.) Afterwards WORKDIR/report.{json,md} are rebuilt with the sweep's
tables and plots (`write_sweep_report`).

Cells run apart and assembled later (one cluster job a cell, or one device session a cell):

  python -m wmdagger_jax.sweep --sweep sweeps/push_demos:gpu --workdir W --points 3       # one cell
  python -m wmdagger_jax.sweep --sweep sweeps/push_demos:gpu --workdir W --report-only    # the table

`--points` runs only the cells named (the sweep's other cells are left as they are); `--report-only` runs
nothing and writes the report from the cells WORKDIR/sweeps/<axis>/<x>/ holds, which may be copies of
cells run elsewhere: a cell enters the table only when its evaluate stage's completion record carries
the fingerprint the sweep gives that cell (every stage's config and seed chain into it), so a cell of
another config is refused with the keys that differ; a planned point without an evaluated cell is
"not run" in the table. The report's methods, stages and figures are the base run's (WORKDIR, if it
holds the evaluated base run), else those of the cell whose config equals the base run's (e.g. the
5-shot cell of the demos sweep); with neither, the tables are not written (the run of the base config
is what they sit beside).
"""

from __future__ import annotations

import pathlib
import sys
from typing import NamedTuple

from wmdagger_jax import cli
from wmdagger_jax import config as wm_config
from wmdagger_jax import configs as wm_configs
from wmdagger_jax import parallel, pipeline, rundir
from wmdagger_jax import report as wm_report


def base_config(sweep, point=None):
  """The run config the cell of `point` starts from (None: the sweep's base run): `sweep.bases[point]`
  where the sweep names one for the point, else `sweep.base`; a config (kept as it is) or the name
  or file of one, loaded with `sweep.variant`; configs.ConfigFileError (one line) if that fails."""
  base = sweep.base
  if point is not None and "bases" in sweep and str(point) in sweep.bases:
    base = sweep.bases[str(point)]
  if not isinstance(base, str):
    return base
  spec = f"{base}:{sweep.variant or ''}"
  return wm_configs.load(spec, label=f"sweep base {spec}")


def cell_config(sweep, point):
  """The locked, validated config of the cell of `point`: its base config (base_config), the sweep's
  overrides, then `sweep.key = point` (or the point's `settings`, when the sweep gives it some)."""
  overrides = wm_config.flatten(sweep.overrides) if "overrides" in sweep else {}
  settings = wm_config.flatten(sweep.settings[str(point)]) if "settings" in sweep and str(point) in sweep.settings \
      else {sweep.key: point}
  return with_overrides(base_config(sweep, point), {**overrides, **settings})


def with_overrides(config, overrides: dict):
  """A locked copy of `config` with dotted keys set; KeyError naming an unknown key."""
  cfg = config.copy_and_resolve_references()
  cfg.unlock()
  for key, value in overrides.items():
    *secs, name = key.split(".")
    node = cfg
    for s in secs:
      node = node[s]
    if name not in node:
      raise KeyError(f"sweep override {key!r}: no such config key")
    node[name] = value
  cfg.lock()
  wm_config.validate_config(cfg)
  return cfg


def cell_dir(workdir, axis: str, value) -> pathlib.Path:
  return pathlib.Path(workdir) / "sweeps" / axis / str(value)


def select_points(sweep, text: str) -> list:
  """The points of `sweep` named in `text` (comma-separated, spelled as the cells' directories:
  "3,5", "insert"), in the sweep's order; cli.UsageError naming the sweep's points for any other."""
  names = [t.strip() for t in text.split(",") if t.strip()]
  known = [str(p) for p in sweep.points]
  unknown = [n for n in names if n not in known]
  if not names or unknown:
    raise cli.UsageError(f"--points {text!r}: {'unknown point(s) ' + ', '.join(unknown) if unknown else 'no point'}; "
                         f"the sweep's {sweep.axis} points are {', '.join(known)}")
  return [p for p in sweep.points if str(p) in names]


def run_sweep(sweep, workdir, *, points=None, echo=print, specs=None) -> dict:
  """Runs the cells of `sweep` (points: only these, default all; see the module docstring), then
  write_sweep_report (a cell it refuses is reported through `echo`: the cells run are complete all the
  same); returns {value: pipeline results}."""
  workdir = pathlib.Path(workdir)
  results, sources = {}, [workdir]
  for value in sweep.points if points is None else points:
    cfg = cell_config(sweep, value)
    if not cfg.run.compilation_cache and parallel.compilation_cache_dir() is None:
      # the cells share their programs' compilations, unless JAX was given a cache already (e.g. by
      # JAX_COMPILATION_CACHE_DIR), which is then kept
      cfg = with_overrides(cfg, {"run.compilation_cache": str(workdir.resolve() / "compile_cache")})
    d = cell_dir(workdir, sweep.axis, value)
    linked = rundir.link_matching_stages(cfg, sources, d, specs=specs)
    echo(f"[sweep {sweep.axis}={value}] shared stages: {', '.join(linked) or 'none'}")
    results[value] = pipeline.run(cfg, d, specs=specs, echo=lambda m, v=value: echo(f"[{sweep.axis}={v}] {m}"))
    sources.append(d)
  try:
    write_sweep_report(sweep, workdir, echo=echo, specs=specs)
  except pipeline.StageError as e:  # another cell is stale: the cells run here are complete all the same
    echo(f"[sweep {sweep.axis}] tables not written: {e}")
  return results


def cell_mismatch(config, run_dir, specs=None) -> str | None:
  """Why the run directory `run_dir` is not a run of `config`: the first of its completed stages whose
  fingerprint differs from the one `config` gives it, with the keys that changed; None when every
  completed stage matches."""
  specs = pipeline.registered_stages() if specs is None else specs
  fps = pipeline.fingerprints(config, specs)
  for name in wm_config.STAGES:
    status = pipeline.stage_status(run_dir, name) if name in fps else None
    if status is not None and status["fingerprint"] != fps[name]:
      return f"its {name} stage: " + pipeline.changed_why(pathlib.Path(run_dir), name, specs[name], status, config, fps)
  return None


def _evaluated(config, run_dir, specs) -> bool | None:
  """True: run_dir's evaluate stage is complete and of `config`; None: not complete; False: of another."""
  status = pipeline.stage_status(run_dir, "evaluate")
  if status is None:
    return None
  return status["fingerprint"] == pipeline.fingerprints(config, specs)["evaluate"]


def write_sweep_report(sweep, workdir, *, echo=print, specs=None) -> dict | None:
  """WORKDIR/report.{json,md} with the tables of the sweep's evaluated cells (module docstring); returns
  the report (None when there is no evaluated run of the base config to write it beside). In a
  multi-host job only the main process writes the tables (report.json, report.md); build_report's copies
  of the videos and figures under WORKDIR/report/ are made on every process, as in the report stage.
  pipeline.StageError, before anything is written, when a cell holds a run of another config, or a
  report.json without its evaluation."""
  workdir = pathlib.Path(workdir)
  specs = pipeline.registered_stages() if specs is None else specs
  overrides = wm_config.flatten(sweep.overrides) if "overrides" in sweep else {}
  base_cfg = with_overrides(base_config(sweep), overrides)
  wrong, done, root = [], [], None
  for value in sweep.points:
    d = cell_dir(workdir, sweep.axis, value)
    if not d.is_dir():
      continue
    cfg = cell_config(sweep, value)
    state = _evaluated(cfg, d, specs)
    if state is False:
      wrong.append(f"{d}: {cell_mismatch(cfg, d, specs)}")
    elif state is None and (d / "report.json").exists():
      wrong.append(f"{d}: holds report.json but no completed evaluate stage ({d / 'evaluate' / pipeline.MARKER})")
    elif state:
      done.append(value)
      if root is None and pipeline.fingerprints(cfg, specs)["evaluate"] == pipeline.fingerprints(base_cfg, specs)["evaluate"]:
        root = d
  if wrong:
    raise pipeline.StageError(f"sweep {sweep.axis}: {len(wrong)} cell(s) are not the sweep's (move them away, or "
                              f"run the cell again there with the sweep):\n  " + "\n  ".join(wrong))
  # the base run may list other methods than the sweep's cells (e.g. the whole main table)
  status = pipeline.stage_status(workdir, "evaluate")
  own_methods = ((status or {}).get("config", {}).get("eval") or {}).get("methods")
  base_run_cfg = with_overrides(base_cfg, {"eval.methods": own_methods}) if own_methods else base_cfg
  base_state = _evaluated(base_run_cfg, workdir, specs)
  if base_state is False:
    echo(f"[sweep {sweep.axis}] {workdir} holds a run of another config ({cell_mismatch(base_run_cfg, workdir, specs)}):"
         " its report is left as it is and the sweep's tables are not written")
    return None
  root = workdir if base_state else root
  missing = [str(v) for v in sweep.points if v not in done]
  if root is None:
    echo(f"[sweep {sweep.axis}] no evaluated run of the base config (in {workdir}, or as one of the cells): "
         f"tables not written; cells evaluated: {', '.join(map(str, done)) or 'none'}")
    return None
  rep = wm_report.build_report(base_run_cfg if base_state else base_cfg, root, workdir / "report", sweeps_root=workdir,
                               sweep_points={sweep.axis: list(sweep.points)}, sweep_cells={sweep.axis: done})
  if not parallel.is_main_process():  # a multi-host job: every process reads the cells, one writes the tables
    return rep
  wm_report.write_report(rep, workdir / "report")
  wm_report.copy_to_workdir(rep, workdir)
  echo(f"[sweep {sweep.axis}] report: {workdir / 'report.md'} ({len(done)} of {len(sweep.points)} cells"
       + (f"; not run: {', '.join(missing)})" if missing else ")"))
  return rep


class SweepArgs(NamedTuple):
  sweep: object           # the sweep's config (None with help)
  workdir: str | None
  help: bool
  points: list | None = None  # --points: only these cells (None: all)
  report_only: bool = False   # --report-only: run nothing, write the report from the cells present


def parse_sweep_args(args: list[str]) -> SweepArgs:
  """SweepArgs of `--sweep SPEC [--workdir DIR] [--points X,Y] [--report-only] [--config.KEY=VALUE ...]`;
  cli.UsageError (one line). Each --config.KEY=VALUE or --config.KEY VALUE (typed by the base config's value, as
  `python -m wmdagger_jax.train` types it) joins the sweep's overrides, so it holds in every cell and in
  the base run; the swept key and the keys a point sets itself are refused."""
  if any(a in ("-h", "--help", "-help", "--helpfull") for a in args):
    return SweepArgs(None, None, True)
  spec = workdir = points_text = None
  report_only = False
  flags = []  # (key, text or None for a bare boolean flag)
  i = 0
  while i < len(args):
    name, eq, value = args[i].partition("=")
    if name in ("--sweep", "--workdir", "--points"):
      if not eq:
        if i + 1 >= len(args) or args[i + 1].startswith("--"):
          raise cli.UsageError(f"{name} needs a value")
        value, i = args[i + 1], i + 1
      if name == "--sweep":
        spec = value
      elif name == "--workdir":
        workdir = value
      else:
        points_text = value
    elif name == "--report-only" and not eq:
      report_only = True
    elif name.startswith(("--config.", "--noconfig.")):
      following = None  # `--config.KEY VALUE`: VALUE is the key's unless the key is a boolean (resolved below)
      if name.startswith("--config.") and not eq and i + 1 < len(args) and not args[i + 1].startswith("--"):
        following, i = args[i + 1], i + 1
      flags.append((name.split(".", 1)[1], "false" if name.startswith("--noconfig.") else (value if eq else None),
                    following))
    else:
      raise cli.UsageError(f"unexpected argument {args[i]!r}; expected --sweep NAME[:VARIANT], --workdir DIR, "
                           "--points X[,Y...], --report-only and --config.KEY=VALUE")
    i += 1
  if report_only and points_text is not None:
    raise cli.UsageError("--report-only runs no cell: drop --points (the report takes every evaluated cell)")
  if spec is None:
    raise cli.UsageError(f"--sweep is required, e.g. --sweep {wm_configs.SWEEPS[0]}:tiny (packaged: "
                         f"{', '.join(wm_configs.SWEEPS)}; or FILE.py[:VARIANT])")
  try:
    sweep = wm_configs.load(spec, sweep=True)
    for key in ("base", "variant", "axis", "key", "points"):
      if key not in sweep:
        raise cli.UsageError(f"--sweep {spec}: the sweep has no {key!r} (expected base, variant, axis, key, points)")
    base = base_config(sweep)
    if flags:
      sweep = with_cli_overrides(sweep, base, _space_form_values(flags, base))
    wm_config.validate_config(with_overrides(base, wm_config.flatten(sweep.get("overrides", {}))))
    for point in sweep.points:
      cell_config(sweep, point)  # each cell's base loads and its config is valid
    points = None if points_text is None else select_points(sweep, points_text)
  except wm_configs.ConfigFileError as e:
    raise cli.UsageError(str(e)) from None
  except wm_config.ConfigError as e:
    raise cli.UsageError(f"--sweep {spec}: invalid config: " + "; ".join(e.problems)) from None
  except KeyError as e:
    raise cli.UsageError(f"--sweep {spec}: {e.args[0]}") from None
  return SweepArgs(sweep, workdir, False, points, report_only)


def _space_form_values(flags, base) -> list:
  """[(key, text or None)] of parse_sweep_args' [(key, text, following)]: a `--config.KEY VALUE` takes VALUE
  by `python -m wmdagger_jax.train`'s rule (cli.takes_value, on `base`), else VALUE is refused as train
  refuses it."""
  out = []
  for key, text, following in flags:
    if following is not None:
      if not cli.takes_value(base, key):
        raise cli.unexpected_argument(following)
      text = following
    out.append((key, text))
  return out


def with_cli_overrides(sweep, base, flags):
  """A copy of `sweep` whose overrides also hold the command line's --config.KEY=VALUE `flags` [(key,
  text or None)], each value typed by `base`'s (cli.apply_override); UsageError for the swept key, a key
  some point sets itself (`settings`), or what apply_override refuses (an unknown key, a bad value)."""
  own = {sweep.key} | {k for pt in sweep.get("settings", {}).values() for k in wm_config.flatten(pt)}
  typed = base.copy_and_resolve_references()
  values = {}
  for key, text in flags:
    if key in own:
      raise cli.UsageError(f"--config.{key}: the sweep sets {key} itself (its points: "
                           f"{', '.join(map(str, sweep.points))}); sweep another key or edit the sweep file")
    cli.apply_override(typed, key, text)
    values[key] = wm_config.flatten(typed)[key]
  out = sweep.copy_and_resolve_references()
  out.unlock()
  merged = {**(wm_config.flatten(out.overrides) if "overrides" in out else {}), **values}
  nested = {}
  for key, value in merged.items():
    *secs, name = key.split(".")
    node = nested
    for sec in secs:
      node = node.setdefault(sec, {})
    node[name] = value
  out.overrides = nested
  return out


def main(argv: list[str] | None = None) -> int:
  """`python -m wmdagger_jax.sweep --sweep NAME[:VARIANT] [--workdir DIR] [--points X,Y | --report-only]
  [--config.KEY=VALUE ...]`; returns the exit status (2 and one line on stderr for a usage or config
  error, or a cell --report-only refuses; 1 when --report-only finds no evaluated run of the base config
  to write the tables beside)."""
  argv = sys.argv if argv is None else list(argv)
  try:
    sweep, workdir, want_help, points, report_only = parse_sweep_args(argv[1:])
  except cli.UsageError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  if want_help:
    print(__doc__.strip() + f"\n\nPackaged sweeps: {', '.join(wm_configs.SWEEPS)}")
    return 0
  base = base_config(sweep)
  workdir = workdir or str(pipeline.default_workdir(base))
  try:
    if report_only:
      return 0 if write_sweep_report(sweep, workdir) is not None else 1
    parallel.configure_xla()  # the entry point's one side effect: before JAX starts (parallel.py)
    out = run_sweep(sweep, workdir, points=points)
  except pipeline.StageError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  print("sweep:", ", ".join(f"{k}: {v.get('evaluate')}" for k, v in out.items()))
  return 0


if __name__ == "__main__":
  sys.exit(main())
