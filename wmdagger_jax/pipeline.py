"""The pipeline: named stages run in order, each resumable, each recorded with its config.

A stage is a function `fn(ctx: StageContext) -> dict` registered with `@stage(...)` in the module
`wmdagger_jax.stages.<name>`. The pipeline imports those modules lazily: a stage whose module does
not exist yet is reported as "not built" (and so is everything downstream of it), never faked.

On disk, for a run directory DIR:
  DIR/config.json        the resolved config of the last run started here (every key, overrides
                         applied), written once the run's plan is accepted, before any stage runs.
  DIR/<stage>.partial/   while a stage runs; its files stay there if the run is interrupted, and the
                         stage resumes from them (e.g. training checkpoints) when re-run with the same
                         config. `_started.json` records the fingerprint it was started with.
  DIR/<stage>/           once complete: the partial directory renamed atomically, with `_stage.json`
                         holding the fingerprint, the config values the stage depends on, a summary
                         and timings. A complete stage is skipped.
  DIR/logs/              metrics.jsonl and TensorBoard events of every stage.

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
import shutil
import sys
import time
from typing import Any, Callable, Iterable

from wmdagger_jax import config as wm_config
from wmdagger_jax import metrics as wm_metrics

MARKER = "_stage.json"
STARTED = "_started.json"
CONFIG_JSON = "config.json"


class StageError(RuntimeError):
  """A stage cannot run as asked (config changed, dependency missing); the message says why."""


@dataclasses.dataclass(frozen=True)
class StageSpec:
  name: str
  fn: Callable[["StageContext"], dict]
  sections: tuple[str, ...]
  deps: tuple[str, ...]


_REGISTRY: dict[str, StageSpec] = {}


def stage(name: str, *, sections: Iterable[str], deps: Iterable[str] = ()):
  """Registers `fn(ctx) -> summary dict` as pipeline stage `name`.

  sections: config sections (and top-level keys, e.g. "seed") whose values the outputs depend on.
  deps: upstream stages whose outputs this stage reads (`ctx.input_dir(dep)`).
  """
  if name not in wm_config.STAGES:
    raise ValueError(f"unknown stage {name!r}; the pipeline's stages are {wm_config.STAGES}")
  deps = tuple(deps)
  for d in deps:
    if wm_config.STAGES.index(d) >= wm_config.STAGES.index(name):
      raise ValueError(f"stage {name!r} cannot depend on {d!r}, which runs after it")

  def register(fn):
    _REGISTRY[name] = StageSpec(name, fn, tuple(sections), deps)
    return fn

  return register


def registered_stages() -> dict[str, StageSpec]:
  """Imports `wmdagger_jax.stages.<name>` for every stage that is built; returns the registry."""
  for name in wm_config.STAGES:
    if name in _REGISTRY:
      continue
    module = f"wmdagger_jax.stages.{name}"
    try:
      importlib.import_module(module)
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

  def input_dir(self, stage_name: str) -> pathlib.Path:
    d = self.workdir / stage_name
    if not (d / MARKER).exists():
      raise StageError(f"stage {self.name!r} needs the outputs of {stage_name!r}, which is not complete in "
                       f"{self.workdir}")
    return d

  def progress(self, iterable=None, *, total=None, desc=None, initial=0):
    from tqdm.auto import tqdm
    return tqdm(iterable, total=total, desc=f"[{self.name}] {desc}" if desc else f"[{self.name}]",
                initial=initial, disable=not (self.is_main and self.config.run.progress),
                dynamic_ncols=True, mininterval=1.0, file=sys.stderr)

  def write_json(self, relpath: str, obj) -> pathlib.Path:
    """Writes JSON atomically (temp file + rename) under out_dir."""
    return write_json_atomic(self.out_dir / relpath, obj)


def write_json_atomic(path: pathlib.Path, obj) -> pathlib.Path:
  path = pathlib.Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
  tmp.write_text(json.dumps(obj, indent=2, sort_keys=True, default=_json_default), encoding="utf-8")
  os.replace(tmp, path)
  return path


def _json_default(o):
  if hasattr(o, "tolist"):
    return o.tolist()
  if isinstance(o, pathlib.Path):
    return str(o)
  raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _section_values(config, spec: StageSpec) -> dict[str, Any]:
  out = {}
  for sec in spec.sections:
    value = config[sec]
    out[sec] = value.to_dict() if hasattr(value, "to_dict") else value
  return out


def fingerprints(config, specs: dict[str, StageSpec]) -> dict[str, str]:
  """Fingerprint of every registered stage, chained through its dependencies."""
  fps: dict[str, str] = {}
  for name in wm_config.STAGES:
    spec = specs.get(name)
    if spec is None or any(d not in fps for d in spec.deps):
      continue
    payload = {"stage": name, "seed": config.seed, "config": _section_values(config, spec),
               "deps": {d: fps[d] for d in spec.deps}}
    blob = json.dumps(payload, sort_keys=True, default=_json_default).encode()
    fps[name] = hashlib.sha256(blob).hexdigest()[:16]
  return fps


def method_fingerprint(config, stage_name: str, method: str, specs: dict[str, StageSpec] | None = None) -> str:
  """The fingerprint `stage_name` would have in a run of `config` with eval.methods = `method` alone.

  The per-method stages (policy, evaluate) store it with each method's outputs, so a run whose
  eval.methods gains or loses a method (re-run with run.overwrite=True) reuses every method whose
  inputs did not change instead of training and evaluating it again."""
  cfg = config.copy_and_resolve_references()
  cfg.unlock()
  cfg.eval.methods = method
  return fingerprints(cfg, registered_stages() if specs is None else specs)[stage_name]


def link_outputs(src_root: pathlib.Path, dst_root: pathlib.Path, relpaths: Iterable[str]) -> None:
  """Each of `relpaths` (a file or a directory) of src_root appears under dst_root as hard links
  (copies where the filesystem refuses), whole or not at all (built beside it, then renamed); a path
  missing in src_root, or already in dst_root, is skipped. The per-method stages use it to take a
  method's outputs from their last complete run (workdir/<stage>/, replaced only once this run
  completes) into out_dir; outputs are only ever replaced by rename, never edited, so a link is safe."""
  for rel in relpaths:
    src, dst = pathlib.Path(src_root) / rel, pathlib.Path(dst_root) / rel
    if dst.exists() or not src.exists():
      continue
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_name(f".{dst.name}.link{os.getpid()}")
    if tmp.exists():
      shutil.rmtree(tmp) if tmp.is_dir() else tmp.unlink()
    if src.is_dir():
      shutil.copytree(src, tmp, copy_function=_link_or_copy, symlinks=True)
    else:
      _link_or_copy(src, tmp)
    os.replace(tmp, dst)


def _link_or_copy(src, dst) -> None:
  try:
    os.link(src, dst)
  except OSError:
    shutil.copy2(src, dst)


def _diff(old: dict, new: dict) -> list[str]:
  """Changed keys between the saved config (read back from JSON: tuples are lists) and the live one."""
  new = json.loads(json.dumps(new, default=_json_default))  # the same JSON form as the saved side
  a, b = wm_config.flatten(old), wm_config.flatten(new)
  return [f"{k}: {a.get(k, '<absent>')!r} -> {b.get(k, '<absent>')!r}"
          for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]


def stage_status(workdir: pathlib.Path, name: str) -> dict | None:
  marker = pathlib.Path(workdir) / name / MARKER
  return json.loads(marker.read_text()) if marker.exists() else None


def default_workdir(config) -> pathlib.Path:
  return pathlib.Path("runs") / f"{config.name}_{config.variant}"


def _is_main_process() -> bool:
  try:
    import jax
    return jax.process_index() == 0
  except Exception:  # jax not initialised for multi-process: single process
    return True


def run(config, workdir: str | os.PathLike | None = None, *, echo: Callable[[str], None] = print,
        specs: dict[str, StageSpec] | None = None) -> dict:
  """Runs the selected stages of `config` in `workdir`; returns {stage: status}.

  `specs` replaces the registry (tests use it to drive the mechanism with small stages).
  Status per stage: "done" (ran now), "skipped" (complete with the same config), "not built",
  "blocked" (a dependency is not built or not complete), "not selected".
  """
  wm_config.validate_config(config)
  workdir = pathlib.Path(workdir) if workdir is not None else default_workdir(config)
  specs = registered_stages() if specs is None else specs
  fps = fingerprints(config, specs)
  selected = wm_config.selected_stages(config)
  is_main = _is_main_process()

  # Refuse changed configs before any work starts.
  plan: dict[str, str] = {}
  for name in wm_config.STAGES:
    spec = specs.get(name)
    if name not in selected:
      plan[name] = "not selected"
    elif spec is None:
      plan[name] = "not built"
    elif name not in fps or any(plan.get(d) in ("not built", "blocked") for d in spec.deps):
      plan[name] = "blocked"
    else:
      status = stage_status(workdir, name)
      partial = workdir / f"{name}.partial" / STARTED
      if status is not None and status["fingerprint"] == fps[name]:
        plan[name] = "skipped"
      elif status is not None and not config.run.overwrite:
        changed = _diff(status["config"], _section_values(config, spec))
        why = ("\n    ".join(changed) if changed else "an upstream stage's outputs changed")
        raise StageError(
            f"stage {name!r} in {workdir} was completed with a different config:\n    {why}\n"
            f"Use another --workdir, or --config.run.overwrite=True to replace its outputs.")
      elif partial.exists() and json.loads(partial.read_text())["fingerprint"] != fps[name] \
          and not config.run.overwrite:
        raise StageError(
            f"stage {name!r} has an interrupted run in {partial.parent} started with a different config. "
            f"Use --config.run.overwrite=True to discard it, or re-run with the config it was started with.")
      else:
        plan[name] = "run"
  for name in wm_config.STAGES:
    spec = specs.get(name)
    if plan[name] == "run":
      missing = [d for d in spec.deps if plan[d] not in ("run", "skipped") and stage_status(workdir, d) is None]
      if missing:
        raise StageError(f"stage {name!r} needs {missing}, which are not complete in {workdir}; "
                         f"select them too (--config.run.stages) or run them first.")

  not_built = [n for n, s in plan.items() if s == "not built"]
  if not_built:
    echo(f"stages not built yet (skipped): {', '.join(not_built)}")
  if is_main:
    workdir.mkdir(parents=True, exist_ok=True)
    write_json_atomic(workdir / CONFIG_JSON, config.to_dict())  # the resolved config of this run
  logger = wm_metrics.MetricLogger(workdir / "logs", enabled=is_main)
  results = {}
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
      _run_stage(specs[name], config, workdir, fps[name], logger, is_main, echo)
      results[name] = "done"
  finally:
    logger.close()
  return results


def _run_stage(spec: StageSpec, config, workdir: pathlib.Path, fp: str, logger, is_main: bool, echo) -> None:
  final = workdir / spec.name
  partial = workdir / f"{spec.name}.partial"
  if is_main:
    started = partial / STARTED
    if partial.exists() and (not started.exists() or json.loads(started.read_text())["fingerprint"] != fp):
      shutil.rmtree(partial)  # only reached with run.overwrite=True (checked in run())
    partial.mkdir(parents=True, exist_ok=True)
    if not started.exists():
      write_json_atomic(started, {"stage": spec.name, "fingerprint": fp,
                                  "started_at": datetime.datetime.now().isoformat(timespec="seconds")})
  resumed = any(p.name != STARTED for p in partial.iterdir()) if partial.exists() else False
  echo(f"[{spec.name}] {'resuming' if resumed else 'running'} -> {final}")
  logger.event(spec.name, "start", fingerprint=fp, resumed=resumed)
  ctx = StageContext(spec.name, config, workdir, partial, logger, is_main)
  t0, c0 = time.time(), time.process_time()
  summary = spec.fn(ctx) or {}
  seconds, cpu_seconds = time.time() - t0, time.process_time() - c0
  if is_main:
    write_json_atomic(partial / MARKER, {
        "stage": spec.name, "fingerprint": fp, "config": _section_values(config, spec),
        "deps": list(spec.deps), "summary": summary, "seconds": round(seconds, 2),
        "finished_at": datetime.datetime.now().isoformat(timespec="seconds")})
    old = None
    if final.exists():  # overwrite: keep the old outputs until the new ones are in place
      old = workdir / f"{spec.name}.old"
      if old.exists():
        shutil.rmtree(old)
      os.replace(final, old)
    os.replace(partial, final)
    if old is not None:
      shutil.rmtree(old)
  logger.event(spec.name, "done", seconds=round(seconds, 2), summary=summary)
  # CPU seconds of this process (all its threads): on a shared machine the wall time says more about
  # the other jobs than about the stage
  echo(f"[{spec.name}] done in {seconds:.1f}s (cpu {cpu_seconds:.1f}s): "
       f"{json.dumps(summary, default=_json_default)[:300]}")
