"""Slow: the scripted expert over 100 random initial states per task, do-nothing, and "the problem is
real" (open-loop replay of a demo's actions from a slightly moved object fails often).

  timeout 3000 pytest tests/sim/test_expert_slow.py -m slow -q -s      # prints the measured rates
  WMDAGGER_SIM_TASKS=fold timeout 1800 pytest tests/sim/test_expert_slow.py -m slow -q -s -k "rate or nothing"

On CPU every rollout runs in batches of `expert.safe_batch` (8) envs (XLA:CPU deadlock, see there).
"""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wmdagger_jax.sim import env as sim_env
from wmdagger_jax.sim import expert, tasks

pytestmark = pytest.mark.slow
N = 100


def _built(name):
  try:
    tasks.get_task(name)
    return True
  except ValueError:
    return False


TASKS = [t for t in os.environ.get("WMDAGGER_SIM_TASKS", ",".join(tasks.TASKS)).split(",") if _built(t)]
STEPS = {"push": 80, "pick_place": 100, "insert": 130, "fold": 130}


@pytest.fixture(scope="module", params=TASKS)
def setup(request):
  name = request.param
  # no rendering: success depends on physics only (the renderer reads the state after an
  # optimization barrier and feeds nothing back), and it keeps the 600 CPU rollouts per task short
  env = sim_env.Env(tasks.get_task(name), render=False, max_episode_steps=STEPS[name])
  fn = expert.rollout_fn(env, lambda _: expert.expert_controller(env, {"waypoint": 0.01, "timing": 0.15}),
                         STEPS[name])
  traj = expert.run_batches(fn, jax.random.PRNGKey(123), N, expert.safe_batch(N))
  return name, env, traj


def test_expert_success_rate(setup):
  name, env, traj = setup
  rate = traj["success"][:, -1].mean()
  print(f"\n[{name}] expert success over {N} initial states: {rate:.3f}")
  assert rate >= 0.95


def test_do_nothing_fails(setup):
  name, env, traj = setup
  hold = lambda a: expert.replay_controller(a)  # noqa: E731
  fn = expert.rollout_fn(env, hold, STEPS[name])
  first = traj["action"][:, :1]  # the first expert action, held: the gripper stays where it starts
  acts = np.repeat(first, STEPS[name], axis=1)
  out = expert.run_batches(fn, jax.random.PRNGKey(123), N, expert.safe_batch(N), arg=jnp.asarray(acts))
  rate = out["success"][:, -1].mean()
  print(f"\n[{name}] do-nothing success: {rate:.3f}")
  assert rate <= 0.02


@pytest.mark.parametrize("shift", [0.02, 0.04])
def test_open_loop_replay_fails_often(setup, shift):
  """Replay each demo's actions open loop from the same initial state with the object moved by
  `shift` metres: compare with the closed-loop expert from those very states."""
  name, env, traj = setup
  ok = traj["success"][:, -1]
  fn = expert.rollout_fn(env, expert.replay_controller, STEPS[name], perturb=shift)
  out = expert.run_batches(fn, jax.random.PRNGKey(123), N, expert.safe_batch(N), arg=jnp.asarray(traj["action"]))
  open_loop = out["success"][:, -1][ok].mean()
  fe = expert.rollout_fn(env, lambda _: expert.expert_controller(env, {"waypoint": 0.01, "timing": 0.15}),
                         STEPS[name], perturb=shift)
  closed = expert.run_batches(fe, jax.random.PRNGKey(123), N, expert.safe_batch(N))["success"][:, -1].mean()
  print(f"\n[{name}] object moved {shift * 100:.0f} cm: open-loop replay success {open_loop:.3f} "
        f"(failure {1 - open_loop:.3f}), closed-loop expert {closed:.3f}")
  assert closed >= 0.9
  if shift >= 0.04:
    assert open_loop <= 0.8


@pytest.mark.skipif("pick_place" not in TASKS, reason="pick_place not selected")
def test_pick_place_unseen_objects_expert_success_rate():
  """The expert on the 2 held-out object variants (sphere, flat box), same 100 initial-state keys."""
  env = sim_env.Env(tasks.get_task("pick_place", objects="unseen"), render=False,
                    max_episode_steps=STEPS["pick_place"])
  fn = expert.rollout_fn(env, lambda _: expert.expert_controller(env, {"waypoint": 0.01, "timing": 0.15}),
                         STEPS["pick_place"])
  traj = expert.run_batches(fn, jax.random.PRNGKey(123), N, expert.safe_batch(N))
  var = traj["sim_state"]["task_variant"][:, 0]
  assert set(np.round(var).astype(int)) <= {3, 4}
  rate = traj["success"][:, -1].mean()
  print(f"\n[pick_place unseen] expert success over {N} initial states: {rate:.3f}")
  assert rate >= 0.95
