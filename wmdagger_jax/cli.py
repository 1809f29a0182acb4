"""The command line's arguments: `--config SPEC [--config.KEY=VALUE ...] [--workdir DIR] [--print_config]`.

`parse_run_args(args)` turns them into a validated config, or raises `UsageError` whose message is one
line naming the flag or key and what was expected (with the closest key for a typo). Nothing here
imports JAX, so a wrong command line fails in about a second, before any device work.

Syntax (as ml_collections' config flags, whose `--config path:arg` form it keeps):
  --config SPEC             SPEC = FILE.py[:VARIANT] or a packaged NAME[:VARIANT] (`wmdagger_jax.configs`)
  --config.KEY=VALUE        VALUE is parsed as the type of the field it replaces: int, float, bool
                            (true/false), str as written, tuple as `'(64, 64)'` or `64,64`;
                            `--config.KEY VALUE` works too, and a bare `--config.KEY` sets a bool True
  --workdir DIR             the run directory (default runs/<name>_<variant>)
  --print_config            print the resolved config as JSON and exit (nothing runs)
  --verbosity N             absl logging level (default: warnings only)
  -h, --help                the help text below, exit 0
"""

from __future__ import annotations

import ast
import dataclasses
import json

import ml_collections

from wmdagger_jax import config as wm_config
from wmdagger_jax import configs as wm_configs
from wmdagger_jax import methods as methods_registry

OWN_FLAGS = ("--config", "--workdir", "--print_config", "--verbosity", "--help")


class UsageError(ValueError):
  """A command-line or config error a user made; the message is one line."""


@dataclasses.dataclass
class RunArgs:
  """What the command line asked for. `config` is None only with `help`."""

  config: ml_collections.ConfigDict | None
  workdir: str | None = None
  print_config: bool = False
  verbosity: int | None = None
  help: bool = False


def help_text(prog: str = "python -m wmdagger_jax.train") -> str:
  """The --help text: usage, the packaged configs, tasks, variants, stages and methods."""
  methods = "\n".join(f"  {m.name:<20} {m.help}" for m in methods_registry.REGISTRY.values())
  return f"""usage: {prog} --config CONFIG[:VARIANT] [--config.KEY=VALUE ...] [--workdir DIR] [--print_config]

Runs the WM-DAgger pipeline's stages in DIR (default runs/<name>_<variant>); a complete stage is
skipped, an interrupted one resumes. Writes DIR/config.json (the resolved config) and DIR/<stage>/.

  --config CONFIG[:VARIANT]  a packaged config ({', '.join(wm_configs.RUN_CONFIGS)})
                             or the path of a Python file with get_config(variant)
  --config.KEY=VALUE         override one key, e.g. --config.policy.steps=300 (--print_config lists them)
  --workdir DIR              the run directory
  --print_config             print the resolved config as JSON and exit
  --verbosity N              absl logging level (default: warnings only)
  -h, --help                 this text

variants:  tiny (2 CPU cores, CI; minutes per stage), gpu (one H100 / H200; the default)
tasks:     {', '.join(wm_config.TASKS)} (a config per task; --config.sim.task=... on another config)
stages:    {', '.join(wm_config.STAGES)}
           (--config.run.stages=collect,tokenizer runs a subset; the default is all)
methods (--config.eval.methods=bc,wm_dagger; each config's default is every method its task allows):
{methods}

examples:
  {prog} --config push:tiny
  {prog} --config push:tiny --config.run.stages=collect --workdir /tmp/push
  {prog} --config push:gpu --config.data.num_demos=5 --config.eval.methods=bc,wm_dagger
  {prog} --config my_config.py:gpu --print_config
Sweeps over a key: python -m wmdagger_jax.sweep --sweep {wm_configs.SWEEPS[0]}:tiny"""


def _split_flag(arg: str) -> tuple[str, str | None]:
  name, eq, value = arg.partition("=")
  return name, (value if eq else None)


def _find_spec(args: list[str]) -> str | None:
  """The value of --config (the last one given), without parsing anything else."""
  spec = None
  for i, a in enumerate(args):
    name, value = _split_flag(a)
    if name in ("--config", "-config"):
      if value is None:
        if i + 1 >= len(args) or args[i + 1].startswith("--"):
          raise UsageError("--config needs a value: FILE.py[:VARIANT] or NAME[:VARIANT], e.g. --config push:tiny")
        value = args[i + 1]
      spec = value
  return spec


def _type_name(default) -> str:
  if isinstance(default, bool):
    return "true or false"
  if isinstance(default, int):
    return "an integer"
  if isinstance(default, float):
    return "a number"
  if isinstance(default, (tuple, list)):
    return "a tuple such as '(16, 32)'"
  return "a string"


def parse_value(key: str, text: str, default):
  """`text` as the type of `default` (the field's current value); UsageError naming the key."""
  def bad():
    return UsageError(f"--config.{key}={text}: expected {_type_name(default)} (the default is {default!r})")
  if isinstance(default, bool):
    t = text.strip().lower()
    if t in ("true", "1", "yes", "t", "y"):
      return True
    if t in ("false", "0", "no", "f", "n"):
      return False
    raise bad()
  if isinstance(default, int):
    try:
      return int(text)
    except ValueError:
      raise bad() from None
  if isinstance(default, float):
    try:
      return float(text)
    except ValueError:
      raise bad() from None
  if isinstance(default, (tuple, list)):
    try:
      value = ast.literal_eval(text)
    except (ValueError, SyntaxError):
      raise bad() from None
    return tuple(value) if isinstance(value, (tuple, list)) else (value,)
  if default is None:
    try:
      return ast.literal_eval(text)
    except (ValueError, SyntaxError):
      return text
  return text


def _unknown_key(key: str, config) -> UsageError:
  flat = wm_config.flatten(config)
  section, _, _ = key.rpartition(".")
  local = [k for k in flat if k.rpartition(".")[0] == section] if section else []
  hint = wm_config.suggest(key, local) or wm_config.suggest(key, flat)
  return UsageError(f"--config.{key}: unknown config key {key}{hint}")


def apply_override(config, key: str, text: str | None) -> None:
  """Sets `config.<key>` from the command-line text (None: a bare `--config.KEY`, only for bools)."""
  node, parts = config, key.split(".")
  for i, part in enumerate(parts):
    if not isinstance(node, (ml_collections.ConfigDict, dict)) or part not in node:
      raise _unknown_key(key, config)
    if i < len(parts) - 1:
      node = node[part]
  default = node[parts[-1]]
  if isinstance(default, (ml_collections.ConfigDict, dict)):
    first = next(iter(default.keys()), "KEY")
    raise UsageError(f"--config.{key}: {key} is a section, not a value; set one of its keys, e.g. "
                     f"--config.{key}.{first}=...")
  if text is None:
    if not isinstance(default, bool):
      raise UsageError(f"--config.{key} needs a value: expected {_type_name(default)} (the default is {default!r})")
    value = True
  else:
    value = parse_value(key, text, default)
  try:
    node[parts[-1]] = value
  except (TypeError, ValueError) as e:
    raise UsageError(f"--config.{key}={text}: {' '.join(str(e).split())}") from None


def parse_run_args(args: list[str]) -> RunArgs:
  """Parses the command line (without the program name); UsageError (one line) on any mistake.

  The config is loaded, overridden in the order given, and validated (`config.validate_config`,
  which also checks the input files named in it)."""
  if any(a in ("-h", "--help", "-help", "--helpfull", "--helpshort") for a in args):
    return RunArgs(config=None, help=True)
  spec = _find_spec(args)
  if spec is None:
    raise UsageError(f"--config is required, e.g. --config push:tiny (packaged: {', '.join(wm_configs.RUN_CONFIGS)}; "
                     f"or FILE.py[:VARIANT]); --help lists tasks, variants, stages and methods")
  try:
    config = wm_configs.load(spec)
  except wm_configs.ConfigFileError as e:
    raise UsageError(str(e)) from None
  if not isinstance(config, ml_collections.ConfigDict):
    raise UsageError(f"--config {spec}: get_config returned a {type(config).__name__}, expected an ml_collections.ConfigDict")
  out = RunArgs(config=config)
  i = 0
  while i < len(args):
    a = args[i]
    name, value = _split_flag(a)
    takes_next = value is None and i + 1 < len(args) and not args[i + 1].startswith("--")
    if name in ("--config", "-config"):
      i += 1 if value is not None else 2
      continue
    if name.startswith(("--config.", "--noconfig.")):
      key = name.split(".", 1)[1]
      if name.startswith("--noconfig."):
        value = "false"
      elif value is None:
        if takes_value(config, key) and takes_next:
          value, i = args[i + 1], i + 1
      apply_override(config, key, value)
    elif name in ("--workdir", "--verbosity"):
      if value is None:
        if not takes_next:
          raise UsageError(f"{name} needs a value")
        value, i = args[i + 1], i + 1
      if name == "--workdir":
        out.workdir = value
      else:
        try:
          out.verbosity = int(value)
        except ValueError:
          raise UsageError(f"--verbosity={value}: expected an integer (absl logging level)") from None
    elif name in ("--print_config", "--noprint_config"):
      if value is not None and value.lower() not in ("true", "false", "1", "0"):
        raise UsageError(f"{a}: expected true or false")
      out.print_config = name == "--print_config" and (value is None or value.lower() in ("true", "1"))
    elif a.startswith("-"):
      hint = wm_config.suggest(name, OWN_FLAGS)
      raise UsageError(f"unknown flag {name}{hint}; expected --config, --config.KEY=VALUE, --workdir, "
                       f"--print_config or --help")
    else:
      raise unexpected_argument(a)
    i += 1
  try:
    wm_config.validate_config(config)
  except wm_config.ConfigError as e:
    raise UsageError("invalid config: " + "; ".join(e.problems)) from None
  return out


def takes_value(config, key: str) -> bool:
  """Whether `--config.KEY VALUE` takes VALUE as KEY's: for every key but a boolean of `config` (a bare
  boolean flag means true, and the next word is then an argument of its own)."""
  return not isinstance(_lookup(config, key), bool)


def unexpected_argument(arg: str) -> UsageError:
  return UsageError(f"unexpected argument {arg!r} (flags take the form --config.KEY=VALUE)")


def _lookup(config, key: str):
  """The current value at dotted `key`, or None where there is none (apply_override then names it)."""
  node = config
  for part in key.split("."):
    if not isinstance(node, (ml_collections.ConfigDict, dict)) or part not in node:
      return None
    node = node[part]
  return node


def config_json(config) -> str:
  """The resolved config as the JSON that DIR/config.json holds (tuples as lists)."""
  return json.dumps(config.to_dict(), indent=2)
