"""RLDS round trip, TFDS compatibility, append-only rounds, killed writers, foreign layouts."""

import hashlib
import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from wmdagger_jax.data import episodes as E
from wmdagger_jax.data import rlds

tfds = pytest.importorskip("tensorflow_datasets")


def tree_hashes(root):
  """{relative path: sha256} of every file under root (directories included by name)."""
  out = {}
  for d, dirs, files in os.walk(root):
    for n in dirs:
      out[os.path.relpath(os.path.join(d, n), root) + "/"] = "dir"
    for n in files:
      p = os.path.join(d, n)
      out[os.path.relpath(p, root)] = hashlib.sha256(open(p, "rb").read()).hexdigest()
  return out


@pytest.fixture
def eps(make_episode):
  rng = np.random.default_rng(0)
  out = [make_episode(rng, T, meta={"success": bool(T % 2), "seed": int(T), "pivot": [1, 2]})
         for T in (1, 4, 7, 3)]
  out[1]["reward"] = rng.normal(size=4).astype(np.float32)
  del out[2]["meta"]
  return out


def test_round_trip_bit_exact(tmp_path, eps):
  d = rlds.write_episodes(str(tmp_path / "ds"), eps, max_episodes_per_shard=3)
  back = rlds.read_episodes(str(tmp_path / "ds"))
  assert len(back) == len(eps)
  for a, b in zip(eps, back):
    assert E.episodes_equal(a, b), (sorted(a), sorted(b))
  assert back[0]["sim_state"]["qvel"].dtype == np.float64  # float64 kept exactly (bytes encoding)
  assert "reward" in back[1] and "reward" not in back[0]
  # Reading one round folder directly gives the same.
  assert all(E.episodes_equal(a, b) for a, b in zip(eps, rlds.read_episodes(d)))


def test_opens_with_tfds_data_source(tmp_path, eps):
  d = rlds.write_episodes(str(tmp_path / "ds"), eps, max_episodes_per_shard=3)
  src = tfds.builder_from_directory(d).as_data_source("train")
  assert len(src) == len(eps)
  ep = src[2]
  steps = [ep["steps"][t] for t in range(len(ep["steps"]))]
  assert len(steps) == 7
  np.testing.assert_array_equal(np.stack([s["observation"]["image"] for s in steps]), eps[2]["image"])  # tfds' own PNG decoder
  np.testing.assert_array_equal(np.stack([s["action"] for s in steps]), eps[2]["action"])
  assert [bool(s["is_first"]) for s in steps] == [True] + [False] * 6
  assert [bool(s["is_last"]) for s in steps] == [False] * 6 + [True]
  assert not any(bool(s["is_terminal"]) for s in steps)  # no meta -> not known to succeed
  last = src[3]["steps"]  # meta success=True
  assert [bool(last[t]["is_terminal"]) for t in range(3)] == [False, False, True]
  assert ep["episode_metadata"]["task"] == b"push"
  assert json.loads(ep["episode_metadata"]["camera"]) == eps[2]["camera"]
  # All rounds together through tfds' multi-directory builder.
  rlds.append_episodes(str(tmp_path / "ds"), eps[:2])
  dirs = rlds.list_rounds(str(tmp_path / "ds"))
  assert len(tfds.builder_from_directories(dirs).as_data_source("train")) == len(eps) + 2


def test_append_leaves_earlier_rounds_byte_identical(tmp_path, eps):
  root = str(tmp_path / "ds")
  r0 = rlds.write_episodes(root, eps[:2])
  before = tree_hashes(r0)
  r1 = rlds.append_episodes(root, eps[2:], round_name="virtual_a")
  r2 = rlds.append_episodes(root, eps[:1])
  assert tree_hashes(r0) == before
  assert rlds.list_rounds(root) == [r0, r1, r2]  # append order, not name order
  assert os.path.basename(r2) == "round_002"
  back = rlds.read_episodes(root)
  assert all(E.episodes_equal(a, b) for a, b in zip(eps + eps[:1], back))
  with pytest.raises(FileExistsError):
    rlds.write_episodes(root, eps)
  with pytest.raises(FileExistsError):
    rlds.append_episodes(root, eps, round_name="virtual_a")
  big = dict(eps[0], image=np.zeros((1, 10, 6, 3), np.uint8))
  with pytest.raises(ValueError, match="image"):
    rlds.append_episodes(root, [big])
  assert tree_hashes(r0) == before


def test_invalid_episode_is_not_written(tmp_path, eps):
  bad = dict(eps[1], gripper=np.full(4, 2.0, np.float32))
  with pytest.raises(ValueError, match=r"episode '1': field 'gripper' at step 0"):
    rlds.write_episodes(str(tmp_path / "ds"), [eps[0], bad])
  assert not (tmp_path / "ds").exists()  # nothing left behind
  with pytest.raises(ValueError, match="at least one episode"):
    rlds.write_episodes(str(tmp_path / "ds"), iter([]))
  assert not (tmp_path / "ds").exists()


def test_episodes_are_written_from_a_generator_one_at_a_time(tmp_path, eps):
  taken = []

  def gen():
    for i, ep in enumerate(eps):
      taken.append(i)
      yield ep

  rlds.write_episodes(str(tmp_path / "ds"), gen(), max_episodes_per_shard=2)
  assert taken == [0, 1, 2, 3]
  assert all(E.episodes_equal(a, b) for a, b in zip(eps, rlds.read_episodes(str(tmp_path / "ds"))))


KILL_SCRIPT = textwrap.dedent("""
  import os, signal, sys
  import numpy as np
  sys.path.insert(0, {tests!r})
  from episode_factory import random_episode
  from wmdagger_jax.data import rlds
  eps = [random_episode(np.random.default_rng(i), 5) for i in range(6)]
  n = [0]
  real = rlds._to_example
  def dying(ep):
    n[0] += 1
    if n[0] == {kill_at}:
      os.kill(os.getpid(), signal.SIGKILL)
    return real(ep)
  rlds._to_example = dying
  if {kill_at} == 0:  # die after every file and the marker are written, just before the rename
    os.rename = lambda *a: os.kill(os.getpid(), signal.SIGKILL)
  rlds.append_episodes({root!r}, eps, max_episodes_per_shard=2)
""")


@pytest.mark.parametrize("kill_at", [4, 0])
def test_killed_writer_is_never_read_as_complete(tmp_path, eps, kill_at):
  root = str(tmp_path / "ds")
  rlds.write_episodes(root, eps)
  before = tree_hashes(os.path.join(root, "round_000"))
  script = KILL_SCRIPT.format(tests=os.path.join(os.path.dirname(__file__), "..", "helpers"), kill_at=kill_at, root=root)
  proc = subprocess.run([sys.executable, "-c", script], capture_output=True, timeout=120)
  assert proc.returncode == -9, proc.stderr.decode()[-2000:]
  leftovers = [n for n in os.listdir(root) if n.startswith(".tmp-")]
  assert len(leftovers) == 1
  tmp = os.path.join(root, leftovers[0])
  assert any(n.endswith("-00000") for n in os.listdir(tmp))  # a shard was really written
  assert (kill_at == 0) == os.path.exists(os.path.join(tmp, rlds.MARKER))
  back = rlds.read_episodes(root)  # only the complete round
  assert len(back) == len(eps) and all(E.episodes_equal(a, b) for a, b in zip(eps, back))
  with pytest.raises(ValueError, match="incomplete"):
    rlds.read_episodes(tmp)
  assert tree_hashes(os.path.join(root, "round_000")) == before
  # A round folder without its marker (e.g. copied by hand) is refused, not read.
  os.rename(tmp, os.path.join(root, "round_x"))
  if kill_at == 0:
    os.remove(os.path.join(root, "round_x", rlds.MARKER))
  with pytest.raises(ValueError, match="incomplete dataset round"):
    rlds.read_episodes(root)


def write_raw(d, features, examples):
  """A TFDS array_record dataset written by tfds' SequentialWriter alone (another tool's layout)."""
  os.makedirs(d)
  info = tfds.core.DatasetInfo(
      builder=tfds.core.DatasetIdentity(name="other", version="1.0.0", data_dir=d, module_name=""),
      features=tfds.features.FeaturesDict(features))
  w = tfds.core.SequentialWriter(ds_info=info, max_examples_per_shard=10, file_format="array_record")
  w.initialize_splits(["train"])
  w.add_examples({"train": examples})
  w.close_all()
  return d


def oxe_features(H=8, W=6, state_dtype=np.float32, image_shape=None):
  f = tfds.features
  return {
      "steps": f.Dataset({
          "observation": f.FeaturesDict({
              "wrist_image": f.Image(shape=image_shape or (H, W, 3), dtype=np.uint8, encoding_format="png"),
              "state": f.Tensor(shape=(7,), dtype=state_dtype),
              "gripper": f.Scalar(dtype=np.float32)}),
          "action": f.Tensor(shape=(8,), dtype=np.float32),
          "language_instruction": f.Text(),
          "is_first": f.Scalar(dtype=np.bool_), "is_last": f.Scalar(dtype=np.bool_)}),
  }


def oxe_example(ep, images=None, state_dtype=np.float32, is_last=None):
  T = len(ep["image"])
  imgs = images if images is not None else list(ep["image"])
  return {"steps": [{
      "observation": {"wrist_image": rlds._encode_png(imgs[t]), "state": ep["pose"][t].astype(state_dtype),
                      "gripper": ep["gripper"][t]},
      "action": ep["action"][t], "language_instruction": "push the block",
      "is_first": t == 0, "is_last": (t == T - 1) if is_last is None else is_last[t]} for t in range(T)]}


def test_open_x_layout_through_key_map(tmp_path, eps):
  d = write_raw(str(tmp_path / "oxe"), oxe_features(), [oxe_example(ep) for ep in eps])
  defaults = {"source": "expert", "camera": eps[0]["camera"], "hand_eye": eps[0]["hand_eye"]}
  back = rlds.read_episodes(d, key_map={"wrist_image": "image", "state": "pose", "language_instruction": "task"},
                            defaults=defaults)
  for a, b in zip(eps, back):
    for k in ("image", "pose", "gripper", "action"):
      np.testing.assert_array_equal(a[k], b[k])
    assert b["task"] == "push the block"
  with pytest.raises(ValueError, match=r"field 'image': missing from the steps .*key_map"):
    rlds.read_episodes(d, defaults=defaults)


def test_jax_arrays_and_lazy_iteration(tmp_path, eps):
  import jax.numpy as jnp
  as_jax = [{k: (jnp.asarray(v) if isinstance(v, np.ndarray) else v) for k, v in ep.items()} for ep in eps[:2]]
  root = str(tmp_path / "ds")
  rlds.write_episodes(root, as_jax)
  rlds.append_episodes(root, eps[2:])
  it = rlds.iter_episodes(root)
  first = next(it)
  assert E.episodes_equal(first, eps[0])
  assert all(E.episodes_equal(a, b) for a, b in zip(eps[1:], it))
  with pytest.raises(ValueError, match="no round has split 'val'"):
    rlds.iter_episodes(root, split="val")  # checked before the first episode


def test_feature_classes_outside_tfds_are_refused_unimported(tmp_path, eps, monkeypatch):
  d = rlds.write_episodes(str(tmp_path / "ds"), eps)
  planted = tmp_path / "planted"
  planted.mkdir()
  ours = "tensorflow_datasets.core.features.text_feature.Text"
  evil = "evil_features".ljust(len(ours) - len(".Text"), "_")  # same size: the marker's check passes
  (planted / f"{evil}.py").write_text(f"open({str(tmp_path / 'ran')!r}, 'w').write('imported')\n")
  monkeypatch.syspath_prepend(str(planted))
  p = os.path.join(d, "features.json")
  spec = open(p).read()
  open(p, "w").write(spec.replace(ours, f"{evil}.Text", 1))
  with pytest.raises(ValueError, match=rf"features\.json: feature classes outside TFDS's own \({evil}\.Text\)"):
    rlds.read_episodes(str(tmp_path / "ds"))
  assert not (tmp_path / "ran").exists() and evil not in sys.modules


def test_altered_shard_lengths_are_caught(tmp_path, eps):
  d = rlds.write_episodes(str(tmp_path / "ds"), eps)  # one shard of 4 episodes
  p = os.path.join(d, "dataset_info.json")
  text = open(p).read()
  assert text.count('"4"') == 1
  open(p, "w").write(text.replace('"4"', '"2"'))  # same size: the marker's size check passes
  with pytest.raises(ValueError, match=r"reads as 2 episodes, but its writer recorded 4"):
    rlds.read_episodes(str(tmp_path / "ds"))
