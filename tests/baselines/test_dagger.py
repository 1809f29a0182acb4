"""DAgger (baselines/dagger.py): its labelled rollouts vs a sequential step-by-step reference in the
simulator, the labeller following the state, diverged rollouts left out."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wmdagger_jax import config as wm_config
from wmdagger_jax.sim import tasks as sim_tasks


class _Toward:
  """A pose-only policy: move +x 5 mm per step, gripper open (re-planned every step)."""
  execute_steps = 1

  def __call__(self, image, pose, gripper=None, rng=None):
    steps = 0.005 * jnp.arange(1, 3, dtype=jnp.float32)[None, :, None] * jnp.array([1.0, 0.0, 0.0])
    t = pose[:, None, :3] + steps
    q = jnp.broadcast_to(pose[:, None, 3:7], t.shape[:2] + (4,))
    return jnp.concatenate([t, q, jnp.ones(t.shape[:2] + (1,))], -1)


@pytest.mark.slow
@pytest.mark.parametrize("task", sim_tasks.state_labeller_tasks())
def test_dagger_labels_match_a_sequential_reference(task):
  from wmdagger_jax.baselines import dagger
  from wmdagger_jax.sim.env import make_env
  c = wm_config.base_config(variant="tiny")
  c.sim.task = task
  env = make_env(c.sim, render=True, max_episode_steps=6, image_size=(32, 32))
  policy = _Toward()
  keys = jax.random.split(jax.random.PRNGKey(3), 2)
  traj = jax.tree.map(np.asarray, dagger.make_labelled_rollout(env, policy, execute_steps=1, max_steps=6)(
      keys, jax.random.PRNGKey(0)))
  assert traj["label"].shape == (2, 6, 8) and traj["image"].shape == (2, 6, 32, 32, 3)
  step, act = jax.jit(env.step), jax.jit(lambda s, e: dagger.expert_label_fn(env.task)(env, s, e))
  for b in range(2):
    s = jax.jit(env.reset)(keys[b])
    es = env.task.expert_init(env, keys[b], s, {"waypoint": 0.0, "timing": 0.0})
    for t in range(6):
      label, es = act(s, es)
      np.testing.assert_allclose(traj["label"][b, t], np.asarray(label), atol=1e-5)
      # the batched and the single render agree but for edge pixels (pick_place: 1 of 1024 differs)
      assert np.any(traj["image"][b, t] != np.asarray(s.obs["image"]), -1).mean() < 0.01
      a = policy(s.obs["image"][None], s.obs["pose"][None])[0, 0]
      s = step(s, a)
      assert bool(traj["success"][b, t]) == bool(s.info["success"])
  eps = dagger.relabelled_episodes(env, traj, 1)
  from wmdagger_jax.data.episodes import validate_episode
  for ep in eps:
    validate_episode(ep)
  assert sum(len(e["action"]) for e in eps) == 12  # no success in 6 steps: every label kept


@pytest.mark.slow
def test_dagger_labeller_follows_the_state():
  """Beside a noisy expert (the demos' noise) that pushes the bag in, a noise-free labeller labels
  every visited state. With the expert's own history-tracked phase the labeller never leaves its
  approach phase (it waits to pass within 6 mm of its own pre-push point, which the noisy arm
  misses): measured 2026-12-13 on 8 episodes, phase agreement 28 % and a median cosine of -0.35
  between the label's and the actor's motion; the 5-shot DAgger baseline then fell from 53 % to 0 %
  over three rounds on the GPU (RESULTS.md). With `expert_phase` (the phase read from the state):
  82 % agreement, median cosine 0.999, and the labeller alone, in closed loop, succeeds 8 / 8."""
  from wmdagger_jax.baselines import dagger
  from wmdagger_jax.sim import env as sim_env
  from wmdagger_jax.sim import tasks
  T, B = 80, 8
  env = sim_env.Env(tasks.get_task("push"), render=False, max_episode_steps=T)
  task, label = env.task, dagger.expert_label_fn(env.task)
  noisy, clean = {"waypoint": 0.01, "timing": 0.15}, {"waypoint": 0.0, "timing": 0.0}

  def beside(key):  # the actor: the demos' expert; two labellers: history-tracked and state-read phase
    k1, k2 = jax.random.split(key)
    s = env.reset(k1)
    ea, el = task.expert_init(env, k2, s, noisy), task.expert_init(env, k2, s, clean)

    def body(c, _):
      s, ea, eh, ei = c
      a, ea2 = task.expert_act(env, s, ea)
      lh, eh2 = task.expert_act(env, s, eh)
      li, ei2 = label(env, s, ei)
      rec = dict(actor_phase=ea["phase"], hist_phase=eh["phase"], state_phase=task.expert_phase(env, s, ei),
                 a=a, lh=lh, li=li, pose=s.obs["pose"])
      s = env.step(s, a)
      return (s, ea2, eh2, ei2), dict(rec, success=s.info["success"])
    return jax.lax.scan(body, (s, ea, el, el), None, length=T)[1]

  def alone(key):  # the labeller in closed loop
    k1, k2 = jax.random.split(key)
    s = env.reset(k1)

    def body(c, _):
      s, e = c
      a, e = label(env, s, e)
      s = env.step(s, a)
      return (s, e), s.info["success"]
    return jax.lax.scan(body, (s, task.expert_init(env, k2, s, clean)), None, length=T)[1]

  r = jax.tree.map(np.asarray, jax.jit(jax.vmap(beside))(jax.random.split(jax.random.PRNGKey(5), B)))
  assert r["success"][:, -1].mean() >= 7 / 8
  active = r["actor_phase"] <= 2  # approaching, descending, pushing
  motion = lambda x: x[..., :3] - r["pose"][..., :3]  # noqa: E731

  def median_cos(x, y):
    m = active & (np.linalg.norm(y, axis=-1) > 1e-3)
    c = np.sum(x * y, -1) / np.maximum(np.linalg.norm(x, axis=-1) * np.linalg.norm(y, axis=-1), 1e-9)
    return float(np.median(c[m]))

  hist_agree = (r["hist_phase"] == r["actor_phase"])[active].mean()
  state_agree = (r["state_phase"] == r["actor_phase"])[active].mean()
  assert hist_agree < 0.5 and state_agree > 0.7, (hist_agree, state_agree)
  assert median_cos(motion(r["lh"]), motion(r["a"])) < 0.3
  assert median_cos(motion(r["li"]), motion(r["a"])) > 0.95
  solo = np.asarray(jax.jit(jax.vmap(alone))(jax.random.split(jax.random.PRNGKey(6), B)))
  assert solo[:, -1].mean() >= 7 / 8


def _drop_on_table(task, env, d, info):
  """The held object (or plate) put back on the table, upright, 3 cm behind where it is (-x)."""
  from wmdagger_jax.sim.tasks import insert, pick_place
  if task.name == "pick_place":
    p, var = task.object_pos(env, d, info), task._var(info)
    pos = jnp.concatenate([p[:2] - jnp.array([0.03, 0.0]), (jnp.asarray(pick_place.REST_Z)[var] + 0.001)[None]])
    return task.place(env, d, info, pos)
  p = d.xpos[task.plate_body]
  pos = jnp.concatenate([p[:2] - jnp.array([0.03, 0.0]), jnp.array([insert.PLATE_HALF[2] + 0.0005])])
  return task.place(env, d, pos, insert._yaw(d.xquat[task.plate_body]))


@pytest.mark.slow
@pytest.mark.parametrize("name", ["pick_place", "insert"])
def test_grasp_labellers_read_the_phase_from_the_state(name):
  """pick_place / insert: the labeller (`expert_phase` + `expert_act`) beside a noisy expert labels
  what the expert does (phase agreement, direction of motion, gripper command), alone it succeeds,
  and when the object is knocked out of the closed fingers during the carry it goes back and grasps
  again, where the history-tracked expert carries nothing to the goal. Measured 2026-12-13 on 8
  episodes each: pick_place agreement 85 %, cosine 0.9998, gripper 98.6 %, alone 8 / 8; insert 81 %,
  1.000, 99.5 %, 8 / 8 (before the orientation check at the grasp pose: 7 / 8, a plate knocked over);
  after the drop the labeller succeeds 8 / 8 on both, the history-tracked expert 0 / 8."""
  from wmdagger_jax.baselines import dagger
  from wmdagger_jax.sim import env as sim_env
  from wmdagger_jax.sim import tasks
  T, B = 160, 8
  env = sim_env.Env(tasks.get_task(name), render=False, max_episode_steps=T)
  task, label = env.task, dagger.expert_label_fn(env.task)
  noisy, clean = {"waypoint": 0.01, "timing": 0.15}, {"waypoint": 0.0, "timing": 0.0}

  def beside(key):
    k1, k2 = jax.random.split(key)
    s = env.reset(k1)
    ea, el = task.expert_init(env, k2, s, noisy), task.expert_init(env, k2, s, clean)

    def body(c, _):
      s, ea, el = c
      a, ea2 = task.expert_act(env, s, ea)
      li, el2 = label(env, s, el)
      rec = dict(actor=ea["phase"], state=task.expert_phase(env, s, el), a=a, li=li, pose=s.obs["pose"])
      s = env.step(s, a)
      return (s, ea2, el2), dict(rec, success=s.info["success"])
    return jax.lax.scan(body, (s, ea, el), None, length=T)[1]

  def dropped(key, read_state):  # closed loop, the object put back on the table at the first carry step
    k1, k2 = jax.random.split(key)
    s = env.reset(k1)
    act = label if read_state else task.expert_act

    def body(c, _):
      s, e, done = c
      carry = (task.expert_phase(env, s, e) == 4) & ~done
      s = s.replace(data=jax.tree.map(lambda x, y: jnp.where(carry, x, y),
                                      _drop_on_table(task, env, s.data, s.info["task"]), s.data))
      a, e = act(env, s, e)
      s = env.step(s, a)
      return (s, e, done | carry), (s.info["success"], done | carry)
    init = (s, task.expert_init(env, k2, s, clean), jnp.zeros((), bool))
    return jax.lax.scan(body, init, None, length=T)[1]

  r = jax.tree.map(np.asarray, jax.jit(jax.vmap(beside))(jax.random.split(jax.random.PRNGKey(5), B)))
  assert r["success"][:, -1].mean() >= 7 / 8
  active = ~r["success"]
  mv_l, mv_a = r["li"][..., :3] - r["pose"][..., :3], r["a"][..., :3] - r["pose"][..., :3]
  m = active & (np.linalg.norm(mv_a, axis=-1) > 1e-3)
  cos = np.sum(mv_l * mv_a, -1) / np.maximum(np.linalg.norm(mv_l, axis=-1) * np.linalg.norm(mv_a, axis=-1), 1e-9)
  assert (r["state"] == r["actor"])[active].mean() > 0.75
  assert np.median(cos[m]) > 0.95
  assert (np.abs(r["li"][..., 7] - r["a"][..., 7]) < 0.5)[active].mean() > 0.95
  keys = jax.random.split(jax.random.PRNGKey(6), B)
  for read_state in (True, False):
    succ, was_dropped = map(np.asarray, jax.jit(jax.vmap(lambda k: dropped(k, read_state)))(keys))
    assert was_dropped[:, -1].all()  # every episode reached the carry and lost its object
    if read_state:
      assert succ[:, -1].mean() >= 7 / 8, succ[:, -1]
    else:
      assert succ[:, -1].mean() <= 1 / 8, succ[:, -1]


def test_relabelled_episodes_leave_out_diverged_rollouts():
  import types

  from wmdagger_jax import geometry
  from wmdagger_jax.baselines import dagger
  B, T = 3, 6
  env = types.SimpleNamespace(camera=geometry.pinhole(jnp.array([[4.0, 0, 2], [0, 4, 2], [0, 0, 1]]), 4, 4),
                              hand_eye=np.eye(4, dtype=np.float32), task=types.SimpleNamespace(name="pick_place"))
  pose = np.tile(np.array([0, 0, 0.1, 1, 0, 0, 0], np.float32), (B, T, 1))
  label = np.concatenate([pose, np.ones((B, T, 1), np.float32)], -1)
  pose[1, 4, :3] = np.nan  # rollout 1's simulation blew up at step 4
  traj = {"image": np.zeros((B, T, 4, 4, 3), np.uint8), "pose": pose, "gripper": np.ones((B, T), np.float32),
          "label": label, "success": np.zeros((B, T), bool)}
  eps = dagger.relabelled_episodes(env, traj, 1)
  assert len(eps) == 2 and all(np.isfinite(e["pose"]).all() for e in eps)
  np.testing.assert_array_equal(eps[1]["pose"], pose[2])
