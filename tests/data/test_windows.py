"""Windows and action chunks vs brute-force Python loops (scipy rotations as the reference)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from wmdagger_jax.data import windows as W


@pytest.fixture(scope="module")
def episodes():
  import episode_factory
  rng = np.random.default_rng(3)
  return [episode_factory.random_episode(rng, int(T), sim_state=False) for T in rng.integers(1, 12, size=9)] + \
         [episode_factory.random_episode(rng, 1, sim_state=False), episode_factory.random_episode(rng, 15, sim_state=False)]


def _mat(t, q_wxyz):
  T = np.eye(4)
  T[:3, :3] = Rotation.from_quat(np.asarray(q_wxyz, np.float64), scalar_first=True).as_matrix()
  T[:3, 3] = t
  return T


def brute_policy(episodes, horizon, action_mode, rotation_repr):
  out = {"actions": [], "mask": [], "proprio": [], "images": []}
  for ep in episodes:
    T = len(ep["image"])
    for t in range(T):
      M0 = _mat(ep["pose"][t, :3], ep["pose"][t, 3:7])
      chunk, mask = [], []
      for i in range(horizon):
        j = t + i if t + i < T else T - 1
        mask.append(t + i < T)
        a = ep["action"][j]
        M = _mat(a[:3], a[3:7])
        if action_mode == "relative":
          M = np.linalg.inv(M0) @ M
        if rotation_repr == "6d":
          rot = np.concatenate([M[:3, 0], M[:3, 1]])
        else:
          rot = Rotation.from_matrix(M[:3, :3]).as_quat(scalar_first=True)
          rot = -rot if rot[0] < 0 else rot
        chunk.append(np.concatenate([M[:3, 3], rot, [a[7]]]))
      out["actions"].append(chunk)
      out["mask"].append(mask)
      R0 = M0[:3, :3]
      prot = np.concatenate([R0[:, 0], R0[:, 1]]) if rotation_repr == "6d" else \
          (lambda q: -q if q[0] < 0 else q)(Rotation.from_matrix(R0).as_quat(scalar_first=True))
      out["proprio"].append(np.concatenate([ep["pose"][t, :3], prot, [ep["gripper"][t]]]))
      out["images"].append(ep["image"][t])
  return {k: np.array(v) for k, v in out.items()}


@pytest.mark.parametrize("action_mode", W.ACTION_MODES)
@pytest.mark.parametrize("rotation_repr", W.ROTATION_REPRS)
def test_policy_samples_match_brute_force(episodes, action_mode, rotation_repr):
  horizon = 5
  s = W.policy_samples(episodes, horizon, action_mode=action_mode, rotation_repr=rotation_repr)
  ref = brute_policy(episodes, horizon, action_mode, rotation_repr)
  N = sum(len(ep["image"]) for ep in episodes)
  assert s["actions"].shape == (N, horizon, W.action_dim(rotation_repr))
  np.testing.assert_array_equal(s["action_pad_mask"], ref["mask"])
  np.testing.assert_allclose(s["actions"], ref["actions"], atol=2e-5)
  np.testing.assert_allclose(s["proprio"], ref["proprio"], atol=2e-5)
  np.testing.assert_array_equal(s["images"], ref["images"])
  # Both ends: the first step of an episode and its last (all padding but one action).
  last = np.flatnonzero((s["step"] == 0) & (s["episode"] == len(episodes) - 1))[0] + 14
  assert s["action_pad_mask"][last].tolist() == [True] + [False] * 4
  np.testing.assert_array_equal(s["actions"][last, 1:], np.repeat(s["actions"][last, :1], 4, 0))
  lazy = W.policy_samples(episodes, horizon, action_mode=action_mode, rotation_repr=rotation_repr, lazy_images=True)
  np.testing.assert_array_equal(lazy["images"][np.array([3, 0, 7])], s["images"][[3, 0, 7]])


@pytest.mark.parametrize("action_mode", W.ACTION_MODES)
@pytest.mark.parametrize("rotation_repr", W.ROTATION_REPRS)
def test_chunks_round_trip_through_chunk_to_absolute(episodes, action_mode, rotation_repr):
  import jax
  s = W.policy_samples(episodes, 4, action_mode=action_mode, rotation_repr=rotation_repr)
  pose = np.concatenate([ep["pose"] for ep in episodes])
  absolute = np.asarray(jax.jit(W.chunk_to_absolute, static_argnums=(2, 3))(pose, s["actions"], action_mode, rotation_repr))
  steps = np.concatenate([np.minimum(np.arange(len(ep["image"]))[:, None] + np.arange(4), len(ep["image"]) - 1)
                          + off for ep, off in zip(episodes, np.cumsum([0] + [len(e["image"]) for e in episodes[:-1]]))])
  target = np.concatenate([ep["action"] for ep in episodes])[steps]  # [N, 4, 8]
  np.testing.assert_allclose(absolute[..., :3], target[..., :3], atol=3e-5)
  np.testing.assert_allclose(absolute[..., 7], target[..., 7], atol=0)
  dot = np.abs(np.sum(absolute[..., 3:7] * target[..., 3:7], -1))  # q and -q are one rotation
  np.testing.assert_allclose(dot, 1.0, atol=1e-5)
  assert (absolute[..., 3] >= 0).all()


def test_chunk_to_absolute_6d_gram_schmidt_of_noisy_prediction():
  rng = np.random.default_rng(0)
  R = Rotation.random(5, random_state=1).as_matrix()
  six = np.concatenate([R[:, :, 0], R[:, :, 1]], -1) * rng.uniform(0.5, 2, (5, 1))  # unnormalised columns
  chunk = np.concatenate([np.zeros((5, 3)), six, np.full((5, 1), 1.7)], -1).astype(np.float32)
  out = np.asarray(W.chunk_to_absolute(np.array([0, 0, 0, 1, 0, 0, 0], np.float32), chunk, "absolute", "6d"))
  back = Rotation.from_quat(out[:, 3:7], scalar_first=True).as_matrix()
  np.testing.assert_allclose(back, R, atol=1e-5)
  assert (out[:, 7] == 1.0).all()  # gripper clipped to [0, 1]
  with pytest.raises(ValueError, match="10 values"):
    W.chunk_to_absolute(np.zeros(7), np.zeros((3, 8)), "absolute", "6d")


@pytest.mark.parametrize("context,future,stride", [(2, 3, 1), (1, 1, 2), (3, 4, 3)])
def test_wm_windows_match_brute_force(episodes, context, future, stride):
  L = context + future
  out = W.wm_windows(episodes, context, future, stride, short="skip")
  ref = []
  for e, ep in enumerate(episodes):
    T = len(ep["image"])
    s = 0
    while s + L <= T:
      ref.append((e, s))
      s += stride
  assert [(int(e), int(s)) for e, s in zip(out["episode"], out["start"])] == ref
  for n, (e, s) in enumerate(ref):
    ep = episodes[e]
    np.testing.assert_array_equal(out["images"][n], ep["image"][s:s + L])
    np.testing.assert_array_equal(out["actions"][n], ep["action"][s:s + L])
    np.testing.assert_array_equal(out["poses"][n], ep["pose"][s:s + L])
    np.testing.assert_array_equal(out["gripper"][n], ep["gripper"][s:s + L])
  # Both ends of the longest episode (T = 15): first window starts at 0, last ends at T.
  last = [n for n, (e, _) in enumerate(ref) if e == len(episodes) - 1]
  assert ref[last[0]][1] == 0 and ref[last[-1]][1] == (15 - L) // stride * stride
  lazy = W.wm_windows(episodes, context, future, stride, short="skip", lazy_images=True)
  assert lazy["images"].shape == out["images"].shape
  np.testing.assert_array_equal(np.asarray(lazy["images"]), out["images"])


def test_short_episodes_error_or_skip(episodes):
  with pytest.raises(ValueError, match=r"episode \d+: T = \d+ is shorter than a world-model window of context \+ future = 13"):
    W.wm_windows(episodes, 5, 8)
  out = W.wm_windows(episodes, 5, 8, short="skip")
  assert set(out["episode"].tolist()) == {len(episodes) - 1}  # only T = 15 fits
  with pytest.raises(ValueError, match="no episode is long enough"):
    W.wm_windows(episodes, 10, 8, short="skip")


def test_stats_normalise_and_file_round_trip(tmp_path, episodes):
  s = W.policy_samples(episodes, 4, action_mode="relative", rotation_repr="6d")
  stats = W.policy_stats(s, action_mode="relative", rotation_repr="6d", std_floor=1e-3)
  valid = s["actions"][s["action_pad_mask"]]  # [M, 10] brute-force masked reference
  np.testing.assert_allclose(stats["action"]["mean"], valid.mean(0), atol=1e-5)
  np.testing.assert_allclose(stats["action"]["std"], np.maximum(valid.std(0), 1e-3), atol=1e-5)
  assert int(stats["action"]["count"]) == len(valid)
  x = W.normalize(s["actions"], stats["action"])
  np.testing.assert_allclose(x[s["action_pad_mask"]].mean(0), 0, atol=1e-4)
  np.testing.assert_allclose(W.unnormalize(x, stats["action"]), s["actions"], atol=1e-5)
  const = W.compute_action_stats(np.ones((10, 2)), std_floor=0.5)
  assert const["std"].tolist() == [0.5, 0.5]
  path = str(tmp_path / W.STATS_FILE)
  W.save_stats(path, stats)
  back = W.load_stats(path)
  for part in ("action", "proprio"):
    for k in ("mean", "std", "min", "max"):
      np.testing.assert_array_equal(back[part][k], stats[part][k])
  assert back["action_mode"] == "relative" and back["horizon"] == 4
  import jax.numpy as jnp
  y = W.normalize(jnp.asarray(s["actions"]), back["action"])
  np.testing.assert_allclose(np.asarray(y), x, atol=1e-5)
  open(path, "w").write('{"action": {"mean": [0.0], "std": [0.0]}}')
  with pytest.raises(ValueError, match="std > 0"):
    W.load_stats(path)
