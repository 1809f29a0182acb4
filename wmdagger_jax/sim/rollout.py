"""The one closed loop of the sim: envs re-planned every `steps_per_plan` steps, acting step by step.
Evaluation (sim/evaluate.py: the policy's chunk, states frozen once successful), the expert's demos
and play data (sim/expert.py: a controller deciding every step, one plan) and DAgger's labeller
(baselines/dagger.py: the policy acts, the expert labels) are this loop with their own `plan`, `act`
and `after`.

    state, carry, records = closed_loop(jax.vmap(env.step), state, carry, plan=..., act=...,
                                        num_plans=P, steps_per_plan=E)

`step` is `jax.vmap(env.step)` for a batch of envs (state an env.State batch from
jax.vmap(env.reset)) or `env.step` for one env (a loop to vmap whole, as the expert's is). Records
stack [P, E, ...] (`time_major_to_batch` turns a batch's [P, E, B, ...] into [B, P * E, ...]). Pure
and jit-able: two nested lax.scan.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp


def closed_loop(step: Callable, state, carry, *, act: Callable, num_plans: int, steps_per_plan: int,
                plan: Callable | None = None, after: Callable | None = None):
  """Runs num_plans x steps_per_plan control steps from `state`.

  plan(state, carry, i) -> (chunk, carry): at the start of plan i (None: no plan, chunk None);
  act(state, carry, chunk, j, t) -> (action [..., 8], carry, record {name: array}): step j of the
      plan (t = i * steps_per_plan + j overall), recorded before the step;
  after(state, new_state, carry, t) -> (state, carry, record): what becomes of the stepped state
      (default: it is the next state, nothing recorded).
  Returns (final state, final carry, records stacked [num_plans, steps_per_plan, ...])."""

  def plan_body(c, i):
    s, cr = c
    chunk, cr = plan(s, cr, i) if plan is not None else (None, cr)

    def step_body(c, j):
      s, cr = c
      t = i * steps_per_plan + j
      action, cr, rec = act(s, cr, chunk, j, t)
      new = step(s, action)
      s, cr, rec_after = after(s, new, cr, t) if after is not None else (new, cr, {})
      return (s, cr), {**rec, **rec_after}

    return jax.lax.scan(step_body, (s, cr), jnp.arange(steps_per_plan))

  (state, carry), records = jax.lax.scan(plan_body, (state, carry), jnp.arange(num_plans))
  return state, carry, records


def time_major_to_batch(records, num_steps: int):
  """A batch's records [P, E, B, ...] -> [B, T, ...], T = num_steps <= P * E (the first T steps)."""
  def one(x):
    p, e = x.shape[:2]
    return x.reshape((p * e,) + x.shape[2:])[:num_steps].swapaxes(0, 1)
  return jax.tree.map(one, records)
