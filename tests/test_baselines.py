"""Baselines: DAgger's labelled rollouts vs a sequential step-by-step reference in the simulator."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wmdagger_jax import config as wm_config


class _Toward:
  """A pose-only policy: move +x 5 mm per step, gripper open (re-planned every step)."""
  execute_steps = 1

  def __call__(self, image, pose, gripper=None, rng=None):
    steps = 0.005 * jnp.arange(1, 3, dtype=jnp.float32)[None, :, None] * jnp.array([1.0, 0.0, 0.0])
    t = pose[:, None, :3] + steps
    q = jnp.broadcast_to(pose[:, None, 3:7], t.shape[:2] + (4,))
    return jnp.concatenate([t, q, jnp.ones(t.shape[:2] + (1,))], -1)


@pytest.mark.slow
def test_dagger_labels_match_a_sequential_reference():
  from wmdagger_jax.baselines import dagger
  from wmdagger_jax.sim.env import make_env
  c = wm_config.base_config()
  wm_config.apply_tiny(c)
  env = make_env(c.sim, render=True, max_episode_steps=6, image_size=(32, 32))
  policy = _Toward()
  keys = jax.random.split(jax.random.PRNGKey(3), 2)
  traj = jax.tree.map(np.asarray, dagger.make_labelled_rollout(env, policy, execute_steps=1, max_steps=6)(
      keys, jax.random.PRNGKey(0)))
  assert traj["label"].shape == (2, 6, 8) and traj["image"].shape == (2, 6, 32, 32, 3)
  step, act = jax.jit(env.step), jax.jit(lambda s, e: env.task.expert_act(env, s, e))
  for b in range(2):
    s = jax.jit(env.reset)(keys[b])
    es = env.task.expert_init(env, keys[b], s, {"waypoint": 0.0, "timing": 0.0})
    for t in range(6):
      label, es = act(s, es)
      np.testing.assert_allclose(traj["label"][b, t], np.asarray(label), atol=1e-5)
      np.testing.assert_array_equal(traj["image"][b, t], np.asarray(s.obs["image"]))
      a = policy(s.obs["image"][None], s.obs["pose"][None])[0, 0]
      s = step(s, a)
      assert bool(traj["success"][b, t]) == bool(s.info["success"])
  eps = dagger.relabelled_episodes(env, traj, 1)
  from wmdagger_jax.data.episodes import validate_episode
  for ep in eps:
    validate_episode(ep)
  assert sum(len(e["action"]) for e in eps) == 12  # no success in 6 steps: every label kept
