"""The run configs shipped with the package, and how `--config SPEC` finds one.

SPEC is `WHERE[:ARG]`: WHERE is a path to a Python file with a `get_config(arg)` function, or the
name of a packaged config, a file of this folder without `.py`; ARG (the variant, "tiny" or "gpu")
is passed to `get_config`. So after `pip install` these are the same run, from any directory:

  python -m wmdagger_jax.train --config push:tiny
  python -m wmdagger_jax.train --config /path/to/site-packages/wmdagger_jax/configs/push.py:tiny

Run configs: base (the defaults), push, pick_place, insert, fold (one per task of the sim) and
sweeps/push_ablations (the ablation table's methods in one run). Sweep files, for
`python -m wmdagger_jax.sweep --sweep NAME:ARG`: sweeps/push_demos, sweeps/push_samples, sweeps/tasks
(the `sweeps/` prefix may be left out there). A path that exists wins over a name; copy a packaged
file to start a config of your own.
"""

from __future__ import annotations

import difflib
import importlib.util
import pathlib

DIR = pathlib.Path(__file__).resolve().parent
RUN_CONFIGS = ("base", "push", "pick_place", "insert", "fold", "sweeps/push_ablations")
SWEEPS = ("sweeps/push_demos", "sweeps/push_samples", "sweeps/tasks")
VARIANTS = ("tiny", "gpu")


class ConfigFileError(ValueError):
  """A config spec names no file or packaged config, or its get_config failed; one-line message."""


def split_spec(spec: str) -> tuple[str, str | None]:
  """"push:tiny" -> ("push", "tiny"); "push" -> ("push", None). The first ':' splits, as ml_collections'
  `--config path:arg` does."""
  where, sep, arg = str(spec).partition(":")
  return where, (arg if sep else None)


def resolve(spec: str, *, sweep: bool = False) -> tuple[pathlib.Path, str | None]:
  """(config file, ARG) of `spec`. An existing file wins; else a packaged name (for sweeps also without
  its "sweeps/" prefix). ConfigFileError naming the spec and the closest packaged name otherwise."""
  where, arg = split_spec(spec)
  if not where:
    raise ConfigFileError(f"--{'sweep' if sweep else 'config'} {spec!r}: expected FILE.py[:VARIANT] or "
                          f"NAME[:VARIANT]")
  path = pathlib.Path(where).expanduser()
  if path.is_file():
    return path, arg
  names = SWEEPS if sweep else RUN_CONFIGS
  name = where[:-3] if where.endswith(".py") else where
  for candidate in (name, f"sweeps/{name}") if sweep else (name,):
    if candidate in names:
      return DIR / f"{candidate}.py", arg
  flag = "--sweep" if sweep else "--config"
  looks_like_path = where.endswith(".py") or "/" in where.replace("sweeps/", "", 1)
  close = difflib.get_close_matches(pathlib.Path(name).name, [pathlib.Path(n).name for n in names], n=1)
  hint = ""
  if close:
    full = next(n for n in names if pathlib.Path(n).name == close[0])
    hint = f"; did you mean {full}{':' + arg if arg else ''}?"
  what = f"no such file {where!r}" if looks_like_path else f"no config file or packaged config named {where!r}"
  raise ConfigFileError(f"{flag} {spec}: {what} (packaged: {', '.join(names)}){hint}")


def load_file(path: str | pathlib.Path, arg: str | None = None, *, label: str | None = None):
  """`get_config(arg)` of the Python file at `path`; ConfigFileError (one line, starting with `label`,
  default the path) if the file cannot be loaded or its get_config raises."""
  path = pathlib.Path(path)
  label = label or f"config file {path}"
  try:
    spec = importlib.util.spec_from_file_location(f"_wmdagger_config_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
  except Exception as e:  # a user's config file: say where it failed, in one line
    raise ConfigFileError(f"{label}: the file failed to load: {_one_line(e, path)}") from e
  if not callable(getattr(module, "get_config", None)):
    raise ConfigFileError(f"{label}: {path} has no get_config(arg) function")
  try:
    config = module.get_config(arg) if arg is not None else module.get_config()
  except ValueError as e:  # the config's own check of its argument, e.g. an unknown variant
    raise ConfigFileError(f"{label}: {' '.join(str(e).split())}") from e
  except Exception as e:
    raise ConfigFileError(f"{label}: get_config({arg!r}) failed: {_one_line(e, path)}") from e
  if config is None:
    raise ConfigFileError(f"{label}: get_config({arg!r}) returned None (a missing return?)")
  return config


def load(spec: str, *, sweep: bool = False, label: str | None = None):
  """The config (or sweep) that `spec` ("push:tiny", "configs/push.py:gpu", ...) names: the one
  config-file loader of the command line, the sweeps, the notebooks and the benchmarks.
  ConfigFileError (one line, starting with `label`, default the flag and spec) when it fails."""
  path, arg = resolve(spec, sweep=sweep)
  return load_file(path, arg, label=label or f"--{'sweep' if sweep else 'config'} {spec}")


def _one_line(e: BaseException, path: pathlib.Path) -> str:
  """`Type: message` on one line, with the line of `path` where it was raised from, if any."""
  msg = " ".join(str(e).split())
  line = e.lineno if isinstance(e, SyntaxError) else None
  tb = e.__traceback__
  while tb is not None:
    if pathlib.Path(tb.tb_frame.f_code.co_filename).resolve() == path.resolve():
      line = tb.tb_lineno
    tb = tb.tb_next
  return f"{type(e).__name__}: {msg}" + (f" (line {line} of {path.name})" if line else "")
