"""dagger_oracle: classic DAgger (Ross et al. 2011) with the scripted expert as the human labelling
every state the policy visits, the upper bound WM-DAgger approximates without a human
(baselines/dagger.py). Only tasks whose expert reads its phase from the state can label a policy's
states (`sim.tasks.TaskInfo.state_labeller`)."""

from __future__ import annotations

from wmdagger_jax.methods.base import Inputs, Method
from wmdagger_jax.sim import tasks as sim_tasks

ROUNDS_DIR = "dagger_rounds"  # the intermediate policies, in the policy stage's directory (rundir.py)


def build(inputs: Inputs) -> tuple[list, dict]:
  from wmdagger_jax.baselines import dagger  # lazy: this registry is read by the config and the CLI, which import no JAX
  return dagger.training_set(inputs)


METHODS = (Method("dagger_oracle", label="DAgger (oracle expert)", table="main", build=build, outputs=(ROUNDS_DIR,),
                  reads=("collect",), tasks=sim_tasks.state_labeller_tasks(),
                  help="DAgger with the scripted expert labelling the policy's states "
                       f"({', '.join(sim_tasks.state_labeller_tasks())})"),)
