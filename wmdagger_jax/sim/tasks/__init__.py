"""The tasks of the sim: what the rest of the pipeline knows of each without building it (this file
imports neither JAX nor MuJoCo), and `get_task(name)`, which imports its module and builds it.

A task (sim/tasks/base.py's `Task`, one module per task) is an object with (all jit-able, one env,
unbatched):

  name: str
  xml() -> str                                   the MJCF scene (gripper + camera "eye" on body "hand")
  setup(env)                                     resolves ids/addresses once, after the model is built
  randomize(env, rng, data) -> (data, info)      random initial state; info: {name: array} privileged
  success(env, data, info) -> bool []            the success predicate
  expert_init(env, rng, state, noise) -> estate  per-episode expert variation (pytree of arrays)
  expert_act(env, state, estate) -> (action [8], estate)   closed-loop scripted expert (privileged)
  perturb(env, rng, data, info, scale) -> data   moves the task objects by about `scale` metres
  expert_phase(env, state, estate) -> int []     optional: the expert's phase read from the state alone,
                                                 what DAgger's labeller needs (TaskInfo.state_labeller)
"""

from __future__ import annotations

import dataclasses
import importlib


@dataclasses.dataclass(frozen=True)
class TaskInfo:
  """name; summary: one line; config: {variant: {dotted config key: value}}, the task's own config
  values (applied by config.base_config after the variant's); state_labeller: its expert reads its
  phase from the state (`expert_phase`), so it can label any state a policy visits (DAgger)."""

  name: str
  summary: str
  config: dict
  state_labeller: bool


TASKS: dict[str, TaskInfo] = {t.name: t for t in (
    TaskInfo("push", "push a soft bag into a target zone (the paper's Task 1)",
             {"gpu": {"sim.max_episode_steps": 120}, "tiny": {"sim.max_episode_steps": 80}}, True),
    TaskInfo("pick_place", "grasp one of 3 seen (or 2 unseen) objects and drop it into a bin (Task 2)",
             {"gpu": {"sim.max_episode_steps": 150}, "tiny": {"sim.max_episode_steps": 110}}, True),
    TaskInfo("insert", "grasp a thin plate and insert it into a narrow slot (Task 3)",
             {"gpu": {"sim.max_episode_steps": 150}, "tiny": {"sim.max_episode_steps": 130}}, True),
    # the cloth expert's arc is a history of its own: no expert_phase, no DAgger labels
    TaskInfo("fold", "grasp a cloth strip's edge and fold it over, 6-DoF (Task 4)",
             {"gpu": {"sim.max_episode_steps": 150}, "tiny": {"sim.max_episode_steps": 110}}, False),
)}


def state_labeller_tasks() -> tuple[str, ...]:
  """The tasks whose expert can label any state (TaskInfo.state_labeller)."""
  return tuple(name for name, t in TASKS.items() if t.state_labeller)


def get_task(name: str, **kwargs):
  """The Task `name` (its module's make_task(**kwargs)); ValueError naming the known tasks."""
  if name not in TASKS:
    raise ValueError(f"unknown sim task {name!r}; expected one of {sorted(TASKS)}")
  module = f"wmdagger_jax.sim.tasks.{name}"
  try:
    mod = importlib.import_module(module)  # a registry: the task's module is imported when it is built
  except ModuleNotFoundError as e:
    if e.name == module:
      raise ValueError(f"sim task {name!r} is not built yet (no module {e.name})") from e
    raise
  return mod.make_task(**kwargs)
