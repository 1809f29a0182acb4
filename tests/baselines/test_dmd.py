"""The DMD-style baseline (baselines/dmd.py): its frame pairs use each frame's own pose, and every
recovery frame is generated from the pivot frame alone."""

import jax
import numpy as np
from synthetic_plane import make_camera, make_episodes, make_texture, render

from wmdagger_jax import config as wm_config
from wmdagger_jax.aggregation import corrective
from wmdagger_jax.baselines import dmd


def test_dmd_pairs_use_each_frames_own_pose():
  eps = make_episodes(2, 10, size=16, seed=1, source="expert")
  pairs = dmd.pose_pair_episodes(eps, max_stride=4)
  assert [len(p["image"]) for p in pairs] == [10, 10, 5, 5, 3, 3]  # strides 1, 2, 4
  for p, (ep, d) in zip(pairs, [(e, d) for d in (1, 2, 4) for e in eps]):
    np.testing.assert_array_equal(p["image"], ep["image"][::d])
    np.testing.assert_array_equal(p["action"][:, :7], ep["pose"][::d])
    np.testing.assert_array_equal(p["action"][:, 7], ep["gripper"][::d])
  cfg = wm_config.base_config()
  cfg.world_model.reproject_condition = True
  g = dmd.generator_config(cfg)
  assert (g.data.context_frames, g.data.future_frames, g.world_model.condition,
          g.world_model.condition_frame, g.world_model.reproject_condition) == (1, 1, "plucker", "anchor", False)
  assert cfg.data.context_frames == 2  # the run's config is untouched


def test_dmd_generates_each_recovery_frame_from_the_pivot_frame():
  """With a generator that renders the plane scene exactly at the target pose, the DMD frames must be
  the true frames of the recovery phase (checks pairing, batching and padding)."""
  size = 16
  demos = make_episodes(2, 16, size=size, seed=2, source="expert")
  plan = corrective.synthesize_plan(jax.random.key(1), demos, 5, 3, min_angle_deg=120.0, context=2, horizon=2)
  cam, tex, he = make_camera(size), make_texture(0), np.eye(4, dtype=np.float32)
  calls = []

  class ExactGenerator:
    def predict(self, params, context, actions, camera, hand_eye, rng, num_steps, sampler):
      calls.append(len(actions))
      for c, a in zip(np.asarray(context), np.asarray(actions)):  # source = a real frame at its own pose
        hits = [(e, t) for e, ep in enumerate(demos) for t in range(len(ep["pose"]))
                if np.array_equal(ep["pose"][t], a[0, :7])]
        assert hits and np.array_equal(c[0], demos[hits[0][0]]["image"][hits[0][1]])
      return np.stack([render(a[1:2, :7], cam, he, tex) for a in np.asarray(actions)])

  frames = dmd.generate_recovery_frames(ExactGenerator(), None, cam, he, demos, plan, batch_size=4,
                                        num_steps=1, sampler="euler", seed=0)
  assert frames.shape == (5, 6, size, size, 3) and set(calls) == {4}  # 15 pairs in padded batches of 4
  for r in range(5):
    m, ep = plan.pivot[r], demos[plan.episode[r]]
    np.testing.assert_array_equal(frames[r, 3:], render(plan.actions[r, 3:, :7], cam, he, tex))
    np.testing.assert_array_equal(frames[r, :3], np.repeat(ep["image"][m][None], 3, 0))


def test_a_policy_lever_links_the_last_generator_and_a_world_model_change_retrains_it(tmp_path, monkeypatch):
  """train_generator: a generator of the last complete policy stage made with the same generator_key
  is linked into the new stage's directory (policy keys are not in the key); a world-model key that
  the generator reads, or a generator without its key file, trains a new one."""
  import json
  import types

  from wmdagger_jax import configs as wm_configs
  from wmdagger_jax.training import world_model as world_model_lib
  trained = []

  def fake_train(cfg, pairs, tokenizer_dir, out, **kw):
    trained.append(out)
    (out / world_model_lib.META_FILE).write_text("{}")
  monkeypatch.setattr(world_model_lib, "train_world_model", fake_train)
  eps = make_episodes(1, 10, size=16, seed=1, source="expert")
  run = types.SimpleNamespace(root=tmp_path, stage_dir=lambda name: tmp_path / name)

  def inputs(cfg, out_dir):
    return types.SimpleNamespace(config=cfg, run=run, out_dir=out_dir, progress=None, log=lambda *a: None)

  cfg = wm_configs.load("push:tiny")
  first = dmd.train_generator(inputs(cfg, tmp_path / "policy"), eps)  # the first policy stage: trains
  assert trained == [first] and json.loads((first / dmd.KEY_FILE).read_text())["key"] == dmd.generator_key(cfg)
  lever = cfg.copy_and_resolve_references()
  lever.policy.steps += 1
  lever.policy.roundtrip_augment = True
  assert dmd.generator_key(lever) == dmd.generator_key(cfg)
  linked = dmd.train_generator(inputs(lever, tmp_path / "policy.partial"), eps)
  assert trained == [first] and (linked / world_model_lib.META_FILE).samefile(first / world_model_lib.META_FILE)
  other = cfg.copy_and_resolve_references()
  other.world_model.steps += 1
  assert dmd.generator_key(other) != dmd.generator_key(cfg)
  new = dmd.train_generator(inputs(other, tmp_path / "policy.other"), eps)
  assert trained == [first, new]
  (first / dmd.KEY_FILE).unlink()  # a generator from before the key file: not taken
  again = dmd.train_generator(inputs(cfg, tmp_path / "policy.again"), eps)
  assert trained == [first, new, again]
