"""The run configuration: one ml_collections tree, built from the key declarations and checked here.

    config = base_config("pick_place", "tiny")   # every key: declared defaults, the variant, the task's values
    validate_config(config)                      # ConfigError naming each wrong key, type, value or file

Each key is declared once, with its default, its tiny value and its rule (config/keys.py). A task's
own values (episode length, ...) live with the task (`sim.tasks.TaskInfo.config`) and are applied by
`base_config(task, variant)` after the variant's. The packaged config files
(`wmdagger_jax/configs/<task>.py`) are `base_config(task, parse_variant(arg))` plus their own
changes; the command line (`wmdagger_jax/cli.py`) loads them, applies `--config.KEY=VALUE` overrides
and reports errors in one line. `validate_config` is run by the pipeline before any stage starts.

Sections (each stage reads its own, docs/DESIGN.md):
  sim, data, tokenizer, world_model, synthesis, filter, policy, eval, run.
"""

from __future__ import annotations

import difflib
import os
from typing import Any, Callable, Iterable

import ml_collections

from wmdagger_jax import methods as methods_registry
from wmdagger_jax.config import rules
from wmdagger_jax.config.keys import FILE_KEYS, SECTIONS, STAGES, TASKS, VARIANTS, declared  # noqa: F401  (TASKS: the API)
from wmdagger_jax.sim import tasks as sim_tasks

parse_workspace = rules.parse_workspace


def parse_variant(arg: str | None) -> str:
  """The variant a config file's ARG names: "gpu" (the default, also for None or "") or "tiny";
  ValueError otherwise (the one variant parser of every config and sweep file)."""
  variant = (arg or "gpu").strip()
  if variant not in VARIANTS:
    raise ValueError(f"unknown config variant {variant!r}; expected 'tiny' or 'gpu'")
  return variant


def base_config(task: str = "push", variant: str = "gpu") -> ml_collections.ConfigDict:
  """Every key the pipeline knows for `task` in `variant` ("gpu" or "tiny"), locked (values can be
  changed, keys not added): the declared defaults, the variant's values, then the task's own."""
  if task not in sim_tasks.TASKS:
    raise ValueError(f"unknown task {task!r}; expected one of {', '.join(sim_tasks.TASKS)}")
  variant = parse_variant(variant)
  c = ml_collections.ConfigDict()
  for section, keys in SECTIONS.items():
    values = {k.name: k.value(task, variant) for k in keys}
    if section:
      c[section] = ml_collections.ConfigDict(values)
    else:
      c.update(values)
  for key, value in sim_tasks.TASKS[task].config.get(variant, {}).items():
    sec, name = key.split(".")
    c[sec][name] = value
  c.lock()
  return c


# ----------------------------------------------------------------------------------------------------
# Validation


def _downsample(c) -> int:
  """The image -> latent factor the world model sees: tokenizer.downsample, 1 for tokenizer.kind='pixels'."""
  return 1 if c.tokenizer.get("kind", "vae") == "pixels" else c.tokenizer.downsample


def _relations() -> tuple[tuple[str, Callable[[Any], bool]], ...]:
  """Relations between fields: (message, predicate)."""
  return (
      ("policy.execute_steps must be <= policy.horizon", lambda c: c.policy.execute_steps <= c.policy.horizon),
      ("world_model.hidden_size must be divisible by world_model.num_heads",
       lambda c: c.world_model.hidden_size % c.world_model.num_heads == 0),
      ("world_model.guidance != 1 needs world_model.cond_dropout > 0 (an unconditional model to guide from)",
       lambda c: c.world_model.guidance == 1.0 or c.world_model.cond_dropout > 0),
      ("synthesis.guidance != 1 needs world_model.cond_dropout > 0 (an unconditional model to guide from; "
       "synthesis.guidance = 0 takes world_model.guidance)",
       lambda c: synthesis_guidance(c) == 1.0 or c.world_model.cond_dropout > 0),
      ("policy.roundtrip_augment and policy.image_roundtrip exclude each other (augment the raw frames with "
       "round-tripped copies, or round-trip every image)",
       lambda c: not (c.policy.image_roundtrip and c.policy.get("roundtrip_augment", False))),
      ("world_model.warmup_steps must be < world_model.steps",
       lambda c: c.world_model.warmup_steps < c.world_model.steps),
      ("tokenizer.warmup_steps must be < tokenizer.steps", lambda c: c.tokenizer.warmup_steps < c.tokenizer.steps),
      ("policy.warmup_steps must be < policy.steps", lambda c: c.policy.warmup_steps < c.policy.steps),
      ("sim.image_size must be divisible by tokenizer.downsample * world_model.patch_size (downsample 1 "
       "for tokenizer.kind='pixels')",
       lambda c: all(s % (_downsample(c) * c.world_model.patch_size) == 0 for s in c.sim.image_size)),
      ("synthesis.draws must be <= synthesis.deviation_steps (one draw a recovery frame at most)",
       lambda c: c.synthesis.get("draws", 1) <= c.synthesis.deviation_steps),
      ("synthesis.continuation_steps must be >= policy.horizon - 1 (complete action chunks in D_virtual)",
       lambda c: c.synthesis.continuation_steps >= c.policy.horizon - 1),
      ("filter.dinov2_weights must be set when filter.encoder='dinov2'",
       lambda c: c.filter.encoder != "dinov2" or bool(c.filter.dinov2_weights)),
      ("data.play_episode_steps must be > data.context_frames + data.future_frames",
       lambda c: c.data.play_episode_steps > c.data.context_frames + c.data.future_frames),
      ("run.rerun must name only stages that run.stages selects",
       lambda c: set(rerun_stages(c)) <= set(selected_stages(c))),
      ("eval.objects other than 'same' needs sim.task='pick_place' (the one task with object sets)",
       lambda c: c.eval.objects == "same" or c.sim.task == "pick_place"),
  )


def _unsupported(config) -> Iterable[str]:
  """Methods of eval.methods that do not support sim.task (their `tasks`, methods/)."""
  for m in methods(config):
    tasks = methods_registry.REGISTRY[m].tasks
    if config.sim.task not in tasks:
      yield (f"eval.methods: {m} needs a task it supports (one of {', '.join(tasks)}), not "
             f"sim.task={config.sim.task!r}")


def _flatten(tree, prefix=""):
  for key, value in tree.items():
    path = f"{prefix}{key}"
    if isinstance(value, (ml_collections.ConfigDict, dict)):
      yield from _flatten(value, path + ".")
    else:
      yield path, value


def flatten(config) -> dict[str, Any]:
  """Dotted-name view of a config: {"world_model.depth": 12, ...}."""
  return dict(_flatten(config))


def suggest(name: str, candidates: Iterable[str]) -> str:
  """" (did you mean X?)" for the candidate closest to `name`, or ""."""
  close = difflib.get_close_matches(str(name), list(candidates), n=1)
  return f" (did you mean {close[0]}?)" if close else ""


def _check_keys(config, template, prefix="") -> Iterable[str]:
  keys, expected = set(config.keys()), set(template.keys())
  for k in sorted(keys - expected):
    yield f"unknown config key {prefix}{k!s}" + suggest(f"{prefix}{k}", (f"{prefix}{e}" for e in expected))
  for k in sorted(expected - keys):
    yield f"missing config key {prefix}{k!s}"
  for k in sorted(keys & expected):
    a, b = config[k], template[k]
    if isinstance(b, (ml_collections.ConfigDict, dict)):
      if not isinstance(a, (ml_collections.ConfigDict, dict)):
        yield f"config key {prefix}{k} must be a section, got {type(a).__name__}"
      else:
        yield from _check_keys(a, b, f"{prefix}{k}.")
    elif type(a) is not type(b) and not (isinstance(b, float) and isinstance(a, int) and not isinstance(a, bool)):
      if not (isinstance(b, tuple) and isinstance(a, list)):
        yield (f"config key {prefix}{k} has type {type(a).__name__}, expected {type(b).__name__} "
               f"(like the default {b!r})")


class ConfigError(ValueError):
  """A config value a user set is wrong; the message names every offending field, one a line
  (`problems` holds them: the command line prints them on one line)."""

  def __init__(self, problems: str | Iterable[str]):
    self.problems = [problems] if isinstance(problems, str) else list(problems)
    super().__init__("invalid config:\n  " + "\n  ".join(self.problems))


def _check_files(flat: dict[str, Any]) -> Iterable[str]:
  for key, what in FILE_KEYS.items():
    value = flat.get(key)
    if value and not os.path.isfile(os.path.expanduser(str(value))):
      yield f"{key}={value!r}: no such file (expected {what})"


def validate_config(config) -> None:
  """Raises ConfigError naming each wrong key, type or value (the keys' rules, config/keys.py, and the
  relations between them), and each input file (FILE_KEYS) that does not exist, before any work starts."""
  problems = list(_check_keys(config, base_config()))
  if not problems:
    flat = flatten(config)
    for path, key in declared().items():
      ok, expected = key.rule(flat[path])
      if not ok:
        problems.append(f"{path}={flat[path]!r} is invalid: expected {expected}")
  if not problems:
    problems += [msg for msg, pred in _relations() if not pred(config)]
    problems += list(_unsupported(config))
    problems += list(_check_files(flatten(config)))
  if problems:
    raise ConfigError(problems)


def selected_stages(config) -> tuple[str, ...]:
  """The stages `run.stages` selects, in pipeline order."""
  if config.run.stages == "all":
    return STAGES
  wanted = {s.strip() for s in config.run.stages.split(",") if s.strip()}
  return tuple(s for s in STAGES if s in wanted)


def rerun_stages(config) -> tuple[str, ...]:
  """The stages `run.rerun` names (built again though complete), in pipeline order."""
  wanted = {s.strip() for s in config.run.rerun.split(",") if s.strip()}
  return tuple(s for s in STAGES if s in wanted)


def eval_objects(config) -> str | None:
  """pick_place's object set of the evaluation episodes: eval.objects, or sim.objects (the demos' and
  play's) for 'same'; None for the other tasks."""
  if config.sim.task != "pick_place":
    return None
  return config.sim.objects if config.eval.objects == "same" else config.eval.objects


def synthesis_guidance(config) -> float:
  """The classifier-free guidance the synthesised clips are sampled with: synthesis.guidance, or
  world_model.guidance where that is 0 or absent (a config saved before synthesis.guidance existed)."""
  g = float(config.synthesis.get("guidance", 0.0))
  return g if g > 0 else float(config.world_model.guidance)


def policy_reads_tokenizer(config) -> bool:
  """Whether the policies' training images (or copies of them) go through the tokenizer's round trip:
  policy.image_roundtrip or policy.roundtrip_augment (either absent in a config saved before it)."""
  return bool(config.policy.get("image_roundtrip", False) or config.policy.get("roundtrip_augment", False))


def methods(config) -> tuple[str, ...]:
  """The methods `eval.methods` names, in its order."""
  return tuple(s.strip() for s in config.eval.methods.split(",") if s.strip())
