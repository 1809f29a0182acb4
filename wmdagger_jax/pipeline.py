"""The pipeline: named stages run in order, each resumable, each recorded with its config.

A stage is a function `fn(ctx: StageContext) -> dict` registered with `@stage(...)` in the module
`wmdagger_jax.stages.<name>`. The pipeline imports those modules when it runs (by name: this module
is imported by the command line, which imports no JAX): a stage whose module does not exist yet is
reported as "not built" (and so is everything downstream of it), never faked. What each stage
writes in its directory is named by rundir.py.

On disk, for a run directory DIR:
  DIR/config.json        the resolved config of the last run started here (every key, overrides
                         applied), written once the run's plan is accepted, before any stage runs.
  DIR/<stage>.partial/   while a stage runs; its files stay there if the run is interrupted, and the
                         stage resumes from them (e.g. training checkpoints) when re-run with the same
                         config. `_started.json` records the fingerprint it was started with (and
                         the config values and upstream fingerprints behind it). A per-method stage
                         (policy, evaluate) also resumes when only eval.methods changed: its outputs
                         are kept per method, each under the method's own fingerprint; a completed one
                         is renamed back to this directory for it (_extends_methods).
  DIR/<stage>/           once complete: the partial directory renamed atomically, with `_stage.json`
                         holding the fingerprint, the config values the stage depends on, a summary
                         and timings. A complete stage is skipped.
  DIR/<stage>.old/       a replaced stage's previous outputs, between the new ones' rename and their
                         removal (its `_stage.json` is deleted last, so a killed removal stays ours).
  DIR/logs/              metrics.jsonl and TensorBoard events of every stage.
  DIR/_lock.json         while a run holds DIR (workdir.WorkdirLock): a second run is refused naming it.

Only those names are the pipeline's: a `DIR/<stage>/` or `DIR/<stage>.old/` without `_stage.json`
(data put there by hand or by notebook 03), or a `DIR/<stage>.partial/` without `_started.json`, is
never deleted or renamed; the run stops saying what is there. A complete stage is re-run (outputs replaced once the new ones
are complete) by naming it in `run.rerun`; docs/RELIABILITY.md lists every guarantee.

A stage's fingerprint hashes the seed, the config sections it declares and its dependencies'
fingerprints, so a changed `policy` section re-runs only `policy` and what follows it. A stage whose
config changed is refused with the list of changed keys unless `run.overwrite=True`; then its old
outputs are replaced only once the new ones are complete.
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import importlib
import json
import os
import pathlib
import sys
import time
from typing import Any, Callable, Iterable

from tqdm.auto import tqdm

from wmdagger_jax import config as wm_config
from wmdagger_jax import methods as methods_registry
from wmdagger_jax import metrics as wm_metrics
from wmdagger_jax import workdir as wm_workdir
from wmdagger_jax.workdir import StageError, WorkdirInUse, link_outputs  # noqa: F401  (re-exported)

MARKER = "_stage.json"
STARTED = "_started.json"
CONFIG_JSON = "config.json"


@dataclasses.dataclass(frozen=True)
class StageSpec:
  name: str
  fn: Callable[["StageContext"], dict]
  sections: tuple[str, ...]
  deps: tuple[str, ...]
  # outputs kept per method of eval.methods, each recorded with pipeline.method_fingerprint (so an
  # interrupted run resumes when only eval.methods changed: _methods_only_change)
  per_method: bool = False


_REGISTRY: dict[str, StageSpec] = {}


def stage(name: str, *, sections: Iterable[str], deps: Iterable[str] = (), per_method: bool = False):
  """Registers `fn(ctx) -> summary dict` as pipeline stage `name`.

  sections: config sections (and top-level keys, e.g. "seed") whose values the outputs depend on.
  deps: upstream stages whose outputs this stage reads (`ctx.input_dir(dep)`).
  per_method: the stage keeps its outputs per method of eval.methods, each marked with the method's
    `method_fingerprint` and taken as done only under it; an interrupted run of it then resumes when
    only eval.methods changed, keeping the methods it finished.
  """
  if name not in wm_config.STAGES:
    raise ValueError(f"unknown stage {name!r}; the pipeline's stages are {wm_config.STAGES}")
  deps = tuple(deps)
  for d in deps:
    if wm_config.STAGES.index(d) >= wm_config.STAGES.index(name):
      raise ValueError(f"stage {name!r} cannot depend on {d!r}, which runs after it")

  def register(fn):
    _REGISTRY[name] = StageSpec(name, fn, tuple(sections), deps, per_method)
    return fn

  return register


def registered_stages() -> dict[str, StageSpec]:
  """Imports `wmdagger_jax.stages.<name>` for every stage that is built; returns the registry."""
  for name in wm_config.STAGES:
    if name in _REGISTRY:
      continue
    module = f"wmdagger_jax.stages.{name}"
    try:
      importlib.import_module(module)  # by name: a registry (module docstring)
    except ModuleNotFoundError as e:
      if e.name != module:  # the stage exists but something it imports is missing: a real error
        raise
  return dict(_REGISTRY)


@dataclasses.dataclass
class StageContext:
  """What a stage gets: its config, where to write, its inputs, the logger and a progress bar."""

  name: str
  config: Any
  workdir: pathlib.Path
  out_dir: pathlib.Path
  log: wm_metrics.MetricLogger
  is_main: bool = True
  rerun: bool = False  # named in run.rerun: build afresh, reuse nothing from the stage's last outputs

  def input_dir(self, stage_name: str) -> pathlib.Path:
    d = self.workdir / stage_name
    if not (d / MARKER).exists():
      raise StageError(f"stage {self.name!r} needs the outputs of {stage_name!r}, which is not complete in "
                       f"{self.workdir}")
    return d

  def progress(self, iterable=None, *, total=None, desc=None, initial=0):
    """A tqdm bar on stderr named after the stage (off when not the main process or run.progress=False)."""
    return tqdm(iterable, total=total, desc=f"[{self.name}] {desc}" if desc else f"[{self.name}]",
                initial=initial, disable=not (self.is_main and self.config.run.progress),
                dynamic_ncols=True, mininterval=1.0, file=sys.stderr)

  def write_json(self, relpath: str, obj) -> pathlib.Path:
    """Writes JSON atomically (workdir.write_json) under out_dir."""
    return wm_workdir.write_json(self.out_dir / relpath, obj)


def _has_key(config, name: str) -> bool:
  """Whether the config holds the dotted key `name` ("data.num_demos"; ConfigDict's `in` reads no dots)."""
  sec, _, key = name.partition(".")
  return sec in config and hasattr(config[sec], "keys") and key in config[sec]


def _section_values(config, spec: StageSpec) -> dict[str, Any]:
  """The stage's config sections as saved in its _stage.json and fingerprinted; a key at its inert value
  (config/keys.py Key.inert: a key added later, set to "as before") is left out, so that runs made
  before the key existed keep their fingerprints."""
  inert = wm_config.keys.inert_values()
  out = {}
  for sec in spec.sections:
    if sec in inert and (not _has_key(config, sec) or config[sec] == inert[sec]):
      continue  # a single key named as a section (collect's data keys), absent or at its inert value
    value = config[sec]
    value = value.to_dict() if hasattr(value, "to_dict") else value
    if isinstance(value, dict):
      value = {k: v for k, v in value.items() if f"{sec}.{k}" not in inert or v != inert[f"{sec}.{k}"]}
    out[sec] = value
  return out


def fingerprints(config, specs: dict[str, StageSpec]) -> dict[str, str]:
  """Fingerprint of every registered stage, chained through its dependencies."""
  fps: dict[str, str] = {}
  for name in wm_config.STAGES:
    spec = specs.get(name)
    if spec is None or any(d not in fps for d in spec.deps):
      continue
    fps[name] = _fingerprint(name, config.seed, _section_values(config, spec), {d: fps[d] for d in spec.deps})
  return fps


def _fingerprint(name: str, seed, section_values: dict, dep_fps: dict) -> str:
  payload = {"stage": name, "seed": seed, "config": section_values, "deps": dep_fps}
  blob = json.dumps(payload, sort_keys=True, default=wm_workdir.json_default).encode()
  return hashlib.sha256(blob).hexdigest()[:16]


def method_fingerprint(config, stage_name: str, method: str, specs: dict[str, StageSpec] | None = None) -> str:
  """The fingerprint `stage_name` would have in a run of `config` with eval.methods = `method` alone.

  The per-method stages (policy, evaluate) store it with each method's outputs, so a run whose
  eval.methods gains or loses a method (re-run with run.overwrite=True) reuses every method whose
  inputs did not change instead of training and evaluating it again. A method that declares the
  stages its training set comes from (`Method.reads`) has those in place of the policy stage's
  inputs; e.g. BC's ("collect",) keeps its fingerprint whatever the world model, synthesis or filter do."""
  cfg = config.copy_and_resolve_references()
  cfg.unlock()
  cfg.eval.methods = method
  specs = dict(registered_stages() if specs is None else specs)
  reads = methods_registry.get(method).reads
  if reads is not None and wm_config.policy_reads_tokenizer(cfg):  # its images (or copies) through the tokenizer
    reads = (*reads, "tokenizer")
  if reads is not None:
    unknown = set(reads) - set(wm_config.STAGES)
    if unknown:
      raise ValueError(f"method {method!r}: reads={tuple(reads)!r} names unknown stages {sorted(unknown)}; "
                       f"expected some of {wm_config.STAGES}")
    specs["policy"] = dataclasses.replace(specs["policy"], deps=tuple(reads))
  return fingerprints(cfg, specs)[stage_name]


def _diff(old: dict, new: dict) -> list[str]:
  """Changed keys between the saved config (read back from JSON: tuples are lists) and the live one."""
  new = json.loads(json.dumps(new, default=wm_workdir.json_default))  # the same JSON form as the saved side
  a, b = wm_config.flatten(old), wm_config.flatten(new)
  return [f"{k}: {a.get(k, '<absent>')!r} -> {b.get(k, '<absent>')!r}"
          for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]


def stage_status(workdir: pathlib.Path, name: str) -> dict | None:
  """The completion record (`_stage.json`) of stage `name` in workdir, None if the stage is not
  complete; StageError naming the file when it is damaged."""
  return wm_workdir.read_record(
      pathlib.Path(workdir) / name / MARKER, what=f"the completion record of stage {name!r}",
      fix=f"Re-run the stage with --config.run.rerun={name} (its outputs are replaced once the new ones "
          f"are complete), or restore the file.", types={"fingerprint": str, "config": dict})


def _started_record(workdir: pathlib.Path, name: str) -> dict | None:
  return wm_workdir.read_record(
      workdir / f"{name}.partial" / STARTED, what=f"the start record of an interrupted run of stage {name!r}",
      fix=f"--config.run.rerun={name} (or run.overwrite=True) discards that interrupted run and starts the "
          f"stage again.", types={"fingerprint": str})


def default_workdir(config) -> pathlib.Path:
  return pathlib.Path("runs") / f"{config.name}_{config.variant}"


def _is_main_process() -> bool:
  try:
    import jax  # lazy: this module is imported by the command line, which imports no JAX
    return jax.process_index() == 0
  except Exception:  # jax not initialised for multi-process: single process
    return True


def changed_why(workdir, name, spec, status, config, fps) -> str:
  """Why a complete stage's fingerprint differs from this config's: the changed keys, the upstream
  stages re-run since, or a record that no longer matches itself."""
  changed = _diff(status["config"], _section_values(config, spec))
  if changed:
    return "\n    ".join(changed)
  marker = workdir / name / MARKER
  dep_fps, seed = status.get("dep_fingerprints"), status.get("seed", config.seed)
  if not isinstance(dep_fps, dict):  # a record written before dep_fingerprints were kept
    return f"an upstream stage's outputs changed, or the fingerprint in {marker} was edited"
  if seed != config.seed:
    return f"seed: {seed!r} -> {config.seed!r}"
  ups = [d for d in spec.deps if dep_fps.get(d) != fps[d]]
  if ups:
    return f"upstream stage(s) {', '.join(ups)} completed with another config after this one"
  return (f"the fingerprint in {marker} ({status['fingerprint']}) does not match the config and upstream "
          f"fingerprints it records ({_fingerprint(name, seed, status['config'], dep_fps)}): the file was "
          f"edited or damaged. --config.run.rerun={name} rebuilds the stage")


def _method_fingerprints(config, name: str, specs: dict[str, StageSpec]) -> dict[str, str]:
  """{method: method_fingerprint} of a per-method stage for every method of config's eval.methods."""
  return {m: method_fingerprint(config, name, m, specs) for m in wm_config.methods(config)}


def _methods_only_change(spec: StageSpec, started: dict, config, fps: dict, specs: dict) -> list[str] | None:
  """For an interrupted run of a per-method stage started with another fingerprint: the changed keys
  if the run can resume, else None. It can when eval.methods is the only key of the stage's sections
  that changed, the seed and every upstream stage that is not per method are the same, the start
  record matches itself, and each method in both lists keeps its method_fingerprint: the outputs the
  run finished are each marked with that fingerprint, so the stage keeps those of the methods still
  listed (and takes no output as done under another)."""
  old_methods = started.get("method_fingerprints")
  if not spec.per_method or not isinstance(old_methods, dict):
    return None  # not per method, or a start record written before these fields were kept
  changed = _only_methods_changed(spec, started, config)
  if changed is None or any(started["dep_fingerprints"].get(d) != fps[d] for d in spec.deps if not specs[d].per_method):
    return None
  now = _method_fingerprints(config, spec.name, specs)
  return changed if all(now[m] == old_methods[m] for m in now.keys() & old_methods.keys()) else None


def _only_methods_changed(spec: StageSpec, record: dict, config) -> list[str] | None:
  """The changed keys when a stage's start or completion record matches itself (its fingerprint is that of
  the config, seed and upstream fingerprints it holds), has this config's seed, and differs from the
  config in eval.methods alone; else None (an edited or damaged record is not trusted)."""
  old, dep_fps = record.get("config"), record.get("dep_fingerprints")
  if not isinstance(old, dict) or not isinstance(dep_fps, dict) or record.get("seed") != config.seed \
      or _fingerprint(spec.name, record["seed"], old, dep_fps) != record["fingerprint"]:
    return None
  changed = _diff(old, _section_values(config, spec))
  return changed if changed and all(c.startswith("eval.methods: ") for c in changed) else None


def _extends_methods(workdir: pathlib.Path, spec: StageSpec, status: dict, config, fps: dict, specs: dict,
                     extended: set[str]) -> str | None:
  """For a stage completed with another fingerprint: "reopen" when it is a per-method stage whose only
  change is eval.methods (_methods_only_change on its completion record and the method fingerprints
  its start record kept): its directory becomes the interrupted run of the new list again, keeping
  the methods it finished. "replace" when it is a stage computed from such stages (the report): the
  same one change, and every upstream stage that changed is being extended in this run; it is made
  again, its old outputs replaced once the new ones are complete. None otherwise (refused).
  Never for a stage that is a symbolic link (a sweep's cell linked it from its base run) or that has
  an interrupted run beside it."""
  final, partial = workdir / spec.name, workdir / f"{spec.name}.partial"
  if final.is_symlink() or partial.exists() or partial.is_symlink():
    return None
  if spec.per_method:
    started = wm_workdir.read_record(final / STARTED, what=f"the start record of completed stage {spec.name!r}",
                                     fix=f"--config.run.rerun={spec.name} rebuilds the stage.")
    if not started or started.get("fingerprint") != status["fingerprint"]:
      return None  # a record written before the stage kept one, or one that is not this run's
    record = {**status, "method_fingerprints": started.get("method_fingerprints")}
    return "reopen" if _methods_only_change(spec, record, config, fps, specs) else None
  if _only_methods_changed(spec, status, config) is None:
    return None
  ups = [d for d in spec.deps if status["dep_fingerprints"].get(d) != fps[d]]
  return "replace" if ups and all(d in extended for d in ups) else None


def _plan(config, workdir: pathlib.Path, specs, fps) -> tuple[dict[str, str], set[str], set[str], set[str]]:
  """{stage: "run" | "skipped" | "not built" | "blocked" | "not selected"}, the stages whose partial
  directory is discarded before they run, the per-method stages that resume a run of other
  eval.methods (_methods_only_change), and of those the ones that had completed (_extends_methods:
  reopened); StageError (before any work) for a changed config, a damaged record or a directory the
  pipeline did not write."""
  selected = wm_config.selected_stages(config)
  rerun = set(wm_config.rerun_stages(config))
  plan: dict[str, str] = {}
  discard: set[str] = set()
  retarget: set[str] = set()  # per-method stages resumed with another eval.methods
  reopen: set[str] = set()  # of those, the ones completed before: their directory becomes the partial one
  extended: set[str] = set()  # every stage of this run whose only change is eval.methods
  for name in wm_config.STAGES:
    spec = specs.get(name)
    if name not in selected:
      plan[name] = "not selected"
      continue
    if spec is None:
      plan[name] = "not built"
      continue
    if name not in fps or any(plan.get(d) in ("not built", "blocked") for d in spec.deps):
      plan[name] = "blocked"
      continue
    try:
      status = stage_status(workdir, name)
    except StageError:
      if name not in rerun:
        raise
      status = None  # damaged, and to be rebuilt: replaced like any complete stage
    replace = config.run.overwrite or name in rerun
    if status is None:
      wm_workdir.refuse_foreign(workdir / name, MARKER, "is not a completed stage of this pipeline")
    if status is not None and status["fingerprint"] == fps[name] and name not in rerun:
      plan[name] = "skipped"
      continue
    wm_workdir.refuse_foreign(workdir / f"{name}.old", MARKER, "is not the pipeline's")
    if status is not None and status["fingerprint"] != fps[name] and not replace:  # (replace: overwrite or rerun)
      how = _extends_methods(workdir, spec, status, config, fps, specs, extended)
      if how == "reopen":  # the completed per-method stage resumes as its own interrupted run
        reopen.add(name)
        retarget.add(name)
        extended.add(name)
        plan[name] = "run"
        continue
      if how != "replace":
        raise StageError(
            f"stage {name!r} in {workdir} was completed with a different config:\n    "
            f"{changed_why(workdir, name, spec, status, config, fps)}\n"
            f"Use another --workdir, or --config.run.overwrite=True to replace its outputs.")
      extended.add(name)
      replace = True
    partial = workdir / f"{name}.partial"
    try:
      started = _started_record(workdir, name)
    except StageError:
      if not replace:
        raise
      discard.add(name)  # damaged start record: the interrupted run is discarded
      started = None
    if started is None and name not in discard:
      wm_workdir.refuse_foreign(partial, STARTED, "is not an interrupted run of this pipeline")
    elif started is not None and started["fingerprint"] != fps[name]:
      if name not in rerun and _methods_only_change(spec, started, config, fps, specs):
        retarget.add(name)  # resumed: the methods it finished are kept
        extended.add(name)
      elif not replace:
        old = started.get("config")
        changed = _diff(old, _section_values(config, spec)) if isinstance(old, dict) else []
        raise StageError(
            f"stage {name!r} has an interrupted run in {partial} started with a different config"
            + (":\n    " + "\n    ".join(changed) + "\n" if changed else ". ")
            + "Use --config.run.overwrite=True to discard it, or re-run with the config it was started with.")
      else:
        discard.add(name)
    plan[name] = "run"
  for name in wm_config.STAGES:
    if plan[name] == "run":
      missing = [d for d in specs[name].deps if plan[d] not in ("run", "skipped") and stage_status(workdir, d) is None]
      if missing:
        raise StageError(f"stage {name!r} needs {missing}, which are not complete in {workdir}; "
                         f"select them too (--config.run.stages) or run them first.")
  return plan, discard, retarget, reopen


def run(config, workdir: str | os.PathLike | None = None, *, echo: Callable[[str], None] = print,
        specs: dict[str, StageSpec] | None = None) -> dict:
  """Runs the selected stages of `config` in `workdir`; returns {stage: status}.

  `specs` replaces the registry (tests use it to drive the mechanism with small stages).
  Status per stage: "done" (ran now), "skipped" (complete with the same config), "not built",
  "blocked" (a dependency is not built or not complete), "not selected".
  The main process holds the workdir's lock (workdir.WorkdirLock) from before the plan to the end:
  a second run on the same directory is refused naming the first. A read-only workdir is accepted
  when every selected stage is complete (nothing is written, not even the log).
  """
  wm_config.validate_config(config)
  workdir = pathlib.Path(workdir) if workdir is not None else default_workdir(config)
  if workdir.exists() and not workdir.is_dir():
    raise StageError(f"--workdir {workdir} is a file, expected a directory (it is created if missing)")
  specs = registered_stages() if specs is None else specs
  fps = fingerprints(config, specs)
  is_main = _is_main_process()
  lock, created, read_only = wm_workdir.WorkdirLock(workdir, warn=echo), not workdir.exists(), None
  if is_main:
    try:
      workdir.mkdir(parents=True, exist_ok=True)
      lock.acquire()
    except OSError as e:
      read_only = e
  try:
    plan, discard, retarget, reopen = _plan(config, workdir, specs, fps)
    todo = [n for n, s in plan.items() if s == "run"]
    if read_only is not None and todo:
      raise StageError(f"{workdir} is not writable ({read_only.strerror or read_only}) and stages "
                       f"{', '.join(todo)} need to run: make it writable, or copy it and pass the copy as --workdir")
  except BaseException:
    lock.release()
    if created and is_main and workdir.is_dir() and not any(workdir.iterdir()):
      workdir.rmdir()  # refused before any work: leave no empty directory behind
    raise
  not_built = [n for n, s in plan.items() if s == "not built"]
  if not_built:
    echo(f"stages not built yet (skipped): {', '.join(not_built)}")
  if is_main and read_only is None:  # the resolved config of this run (a read-only workdir is left as it is)
    wm_workdir.write_json(workdir / CONFIG_JSON, config.to_dict())
  if todo:
    _open_compilation_cache(config, workdir, echo)
  results = {}
  wandb = (dict(project=config.run.wandb_project, name=config.name, config=config.to_dict())
           if config.run.get("wandb", False) else None)
  logger = wm_metrics.MetricLogger(workdir / "logs", enabled=is_main and bool(todo), wandb=wandb)
  try:
    for name in wm_config.STAGES:
      if plan[name] != "run":
        results[name] = plan[name]
        if plan[name] == "skipped":
          echo(f"[{name}] complete with this config: skipped")
        continue
      # A stage may only start once its deps are on disk.
      for d in specs[name].deps:
        if stage_status(workdir, d) is None:
          raise StageError(f"stage {name!r} needs {d!r}, which did not complete")
      _run_stage(specs[name], config, workdir, fps, logger, is_main, echo, discard=name in discard,
                 rerun=name in wm_config.rerun_stages(config), retarget=name in retarget,
                 reopen=name in reopen, specs=specs)
      results[name] = "done"
  finally:
    logger.close()
    lock.release()
  return results


def _open_compilation_cache(config, workdir: pathlib.Path, echo) -> None:
  """run.compilation_cache (a relative path is under the workdir) as JAX's persistent cache; a
  directory that cannot be made costs the cache only, never the run."""
  path = config.run.get("compilation_cache", "")
  if not path:
    return
  p = pathlib.Path(path).expanduser()
  p = p if p.is_absolute() else workdir / p
  from wmdagger_jax import parallel  # lazy: JAX, which this module's command-line errors do without
  try:
    echo(f"compilation cache: {parallel.use_compilation_cache(p)}")
  except OSError as e:
    echo(f"run.compilation_cache={path!r}: cannot use {p} ({e.strerror or e}); compiling without the cache")


def _run_stage(spec: StageSpec, config, workdir: pathlib.Path, fps: dict, logger, is_main: bool, echo, *,
               discard: bool = False, rerun: bool = False, retarget: bool = False, reopen: bool = False,
               specs: dict[str, StageSpec] | None = None) -> None:
  from wmdagger_jax import profiling  # lazy: JAX, which the command line imports this module without
  fp = fps[spec.name]
  final = workdir / spec.name
  partial = workdir / f"{spec.name}.partial"
  old = workdir / f"{spec.name}.old"
  started = partial / STARTED
  if is_main:
    if discard:  # only with run.overwrite / run.rerun (checked in _plan)
      wm_workdir.remove_tree(partial, STARTED)
    if reopen:  # a completed per-method stage extended with other eval.methods (_plan): one rename makes
      # it the interrupted run it was, then its completion record goes (a kill between the two leaves a
      # record of the old fingerprint in the partial directory, which only the old config moves back)
      os.replace(final, partial)
      (partial / MARKER).unlink(missing_ok=True)
    partial.mkdir(parents=True, exist_ok=True)
    record = {"stage": spec.name, "fingerprint": fp, "config": _section_values(config, spec), "seed": config.seed,
              "dep_fingerprints": {d: fps[d] for d in spec.deps},
              "started_at": datetime.datetime.now().isoformat(timespec="seconds")}
    if spec.per_method:
      record["method_fingerprints"] = _method_fingerprints(config, spec.name, specs or registered_stages())
    if retarget:  # an interrupted per-method run resumed with other eval.methods (_plan)
      before = _started_record(workdir, spec.name)
      echo(f"[{spec.name}] {'extending the completed' if reopen else 'resuming the interrupted'} run started with eval.methods="
           f"{wm_config.flatten(before['config']).get('eval.methods')!r}: the methods it finished are kept, "
           f"now for eval.methods={config.eval.methods!r}")
      wm_workdir.write_json(started, {**record, "started_at": before.get("started_at"),
                                      "methods_changed_at": record["started_at"]})
    elif not started.exists():
      wm_workdir.write_json(started, record)
  from wmdagger_jax import parallel  # lazy: JAX (module docstring)
  parallel.sync_processes(f"stage_open_{spec.name}")  # the others read the partial directory once it is set up
  # a run killed between writing the completion record and the rename: only the rename is left
  done = wm_workdir.read_record(partial / MARKER, what=f"the completion record of stage {spec.name!r}",
                                fix=f"Remove {partial / MARKER}; the stage then finishes again.")
  if done is not None and done["fingerprint"] == fp:
    echo(f"[{spec.name}] completed before an interrupt: moving it into place")
    summary, seconds, cpu_seconds = done.get("summary", {}), done.get("seconds", 0.0), 0.0
    compiled = done.get("compile", {})
  else:
    resumed = any(p.name != STARTED for p in partial.iterdir()) if partial.exists() else False
    echo(f"[{spec.name}] {'resuming' if resumed else 'running'} -> {final}")
    logger.event(spec.name, "start", fingerprint=fp, resumed=resumed)
    ctx = StageContext(spec.name, config, workdir, partial, logger, is_main, rerun=rerun)
    t0, c0 = time.time(), time.process_time()
    try:
      with profiling.compile_stats() as stats:  # the stage's compile time (its fixed cost), cache hits
        summary = spec.fn(ctx) or {}
    except BaseException as e:
      logger.event(spec.name, "stopped", error=f"{type(e).__name__}: {e}"[:500])
      raise
    seconds, cpu_seconds = time.time() - t0, time.process_time() - c0
    compiled = stats.summary()
    if is_main:
      wm_workdir.write_json(partial / MARKER, {
          "stage": spec.name, "fingerprint": fp, "config": _section_values(config, spec), "seed": config.seed,
          "deps": list(spec.deps), "dep_fingerprints": {d: fps[d] for d in spec.deps}, "summary": summary,
          "seconds": round(seconds, 2), "compile": compiled,
          "finished_at": datetime.datetime.now().isoformat(timespec="seconds")})
  if is_main:
    wm_workdir.remove_tree(old, MARKER)  # a leftover of a promotion or removal that was killed
    if final.exists() or final.is_symlink():  # replaced: keep the old outputs until the new ones are in place
      os.replace(final, old)
    os.replace(partial, final)
    wm_workdir.remove_tree(old, MARKER)
  logger.event(spec.name, "done", seconds=round(seconds, 2), compile=compiled, summary=summary)
  # CPU seconds of this process (all its threads): on a shared machine the wall time says more about
  # the other jobs than about the stage
  top = (compiled.get("slowest") or [None])[0]
  compiling = (f", compiling {compiled['compile_seconds']:.1f}s: {compiled['programs']} programs, "
               f"{compiled['cache_hits']} from the cache"
               + (f"; most in {top['fun']}: {top['programs']} for {top['seconds']:.1f}s" if top else "")) \
      if compiled.get("programs") else ""
  echo(f"[{spec.name}] done in {seconds:.1f}s (cpu {cpu_seconds:.1f}s{compiling}): "
       f"{json.dumps(summary, default=wm_workdir.json_default)[:300]}")

