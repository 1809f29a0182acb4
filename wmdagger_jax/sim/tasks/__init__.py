"""Task registry. A task is an object with (all jit-able, one env, unbatched):

  name: str
  xml() -> str                                   the MJCF scene (gripper + camera "eye" on body "hand")
  setup(env)                                     resolves ids/addresses once, after the model is built
  randomize(env, rng, data) -> (data, info)      random initial state; info: {name: array} privileged
  success(env, data, info) -> bool []            the success predicate
  expert_init(env, rng, state, noise) -> estate  per-episode expert variation (pytree of arrays)
  expert_act(env, state, estate) -> (action [8], estate)   closed-loop scripted expert (privileged)
  perturb(env, rng, data, info, scale) -> data   moves the task objects by about `scale` metres
  expert_phase(env, state, estate) -> int []     optional: the expert's phase read from the state alone,
                                                 what DAgger's labeller needs (config.DAGGER_TASKS)
"""

from __future__ import annotations

import importlib

TASK_MODULES = {"push": "push", "pick_place": "pick_place", "insert": "insert", "fold": "fold"}


def get_task(name: str, **kwargs):
  if name not in TASK_MODULES:
    raise ValueError(f"unknown sim task {name!r}; expected one of {sorted(TASK_MODULES)}")
  try:
    mod = importlib.import_module(f"wmdagger_jax.sim.tasks.{TASK_MODULES[name]}")
  except ModuleNotFoundError as e:
    if e.name == f"wmdagger_jax.sim.tasks.{TASK_MODULES[name]}":
      raise ValueError(f"sim task {name!r} is not built yet (no module {e.name})") from e
    raise
  return mod.make_task(**kwargs)
