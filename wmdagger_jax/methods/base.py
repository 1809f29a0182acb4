"""`Method` (what the registry holds) and `Inputs` (what a method's builder gets): methods/__init__.py."""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

from wmdagger_jax.sim import tasks as sim_tasks

TABLES = ("main", "ablation", "diagnostic")


@dataclasses.dataclass
class Inputs:
  """What a method's builder gets (from the policy stage, stages/policy.py):
  config: the run config; run: the RunDir it reads (for a method with overrides, its nested run);
  demos: the task demos D (collect/demos); out_dir: the policy stage's output directory (a builder's
  own files go in `Method.outputs` there); log(name, step, values): the metric logger;
  progress: a tqdm-like progress(iterable=None, total=, desc=); tokenizer_dir: the tokenizer whose round
  trip a policy's images go through (policy.image_roundtrip or roundtrip_augment), for a builder that
  trains policies of its own (DAgger's rounds), else None."""

  config: Any
  run: Any
  demos: list
  out_dir: Any
  log: Callable
  progress: Callable | None = None
  tokenizer_dir: Any = None

  def facts(self, virtual: list | None = None, **extra) -> dict:
    """The training-set facts every method reports: demos and virtual episodes, plus `extra`."""
    return {"demos": len(self.demos), "virtual": len(virtual or ()), **extra}


@dataclasses.dataclass(frozen=True)
class Method:
  """name: eval.methods' spelling; label: its row in the report's tables; help: one line of --help;
  table: "main" (the paper's comparison), "ablation" or "diagnostic" (not in the default lists);
  tasks: the tasks it can run; build(inputs) -> (training episodes, facts for the report);
  overrides: {dotted key: value} of a nested run it is built from; ablates: the method an ablation
  removes a part of (its full row in the ablation table); outputs: what it writes in the policy
  stage's directory besides <name>/ (linked with it when reused); reads: the stages whose outputs its
  build reads, when fewer than all the policy stage's inputs (its policy is then reused across runs
  that change only other stages, and its RunDir refuses any other stage); None: every one."""

  name: str
  label: str
  help: str
  table: str
  build: Callable[[Inputs], tuple[list, dict]]
  tasks: tuple[str, ...] = tuple(sim_tasks.TASKS)
  overrides: dict = dataclasses.field(default_factory=dict)
  ablates: str = ""
  outputs: tuple[str, ...] = ()
  reads: tuple[str, ...] | None = None

  def __post_init__(self):
    if self.table not in TABLES:
      raise ValueError(f"method {self.name!r}: table={self.table!r}; expected one of {TABLES}")
    unknown = set(self.tasks) - set(sim_tasks.TASKS)
    if unknown:
      raise ValueError(f"method {self.name!r}: unknown tasks {sorted(unknown)}")
    if bool(self.ablates) != (self.table == "ablation"):
      raise ValueError(f"method {self.name!r}: an ablation (table='ablation') names the method it ablates, "
                       f"and only an ablation does")
    if self.reads is not None and self.overrides:
      raise ValueError(f"method {self.name!r}: a method built from a nested run (overrides) reads that run's "
                       f"stages; it cannot also declare reads={self.reads!r}")
