"""The methods compared (`eval.methods`), as a registry: one module a method family, each declaring
its methods' name, label, the tasks they support and how each builds its training set.

Every method trains the same policy (architecture, optimiser, steps, initial weights: the policy
section and the seed) on its own training set, so methods differ only in their data. A method is a
`Method`; `build(inputs) -> (episodes, facts)` makes its training set from `Inputs` (the run's
config, its RunDir, the demos D, where to write, the logger), and `overrides` (ablations) makes the
policy stage build it from a nested run of the pipeline with those config values
(policy/variants/<name>/). Adding a method is one module here, listed in FAMILIES.

This registry imports no JAX (the config and the command line read it before any device work); a
builder that needs the library imports it when it runs.
"""

from __future__ import annotations

from wmdagger_jax.methods import bc, dagger_oracle, dmd, oracle_wm, wm_dagger
from wmdagger_jax.methods.base import TABLES, Inputs, Method  # noqa: F401  (the registry's types)

# The registry's order is the report's row order (the paper's tables) and --help's.
FAMILIES = (bc, dmd, wm_dagger, dagger_oracle, oracle_wm)
REGISTRY: dict[str, Method] = {m.name: m for family in FAMILIES for m in family.METHODS}


def names() -> tuple[str, ...]:
  return tuple(REGISTRY)


def get(name: str) -> Method:
  """The Method `name`; ValueError listing the known ones."""
  if name not in REGISTRY:
    raise ValueError(f"eval.methods: unknown method {name!r}; expected one of {', '.join(REGISTRY)}")
  return REGISTRY[name]


def default_methods(task: str) -> str:
  """eval.methods a task's config starts from: every method of the paper's tables (no diagnostics)
  that supports the task, in table order."""
  return ",".join(m.name for m in REGISTRY.values() if m.table != "diagnostic" and task in m.tasks)


def in_table(table: str) -> tuple[str, ...]:
  """The rows of one of the report's tables, in order; the ablation table starts with the methods its
  ablations ablate (the full method)."""
  rows = tuple(m.name for m in REGISTRY.values() if m.table == table)
  if table == "ablation":
    rows = tuple(dict.fromkeys(REGISTRY[r].ablates for r in rows)) + rows
  return rows


def label(name: str) -> str:
  return REGISTRY[name].label if name in REGISTRY else name
