"""The stage mechanism: atomic completion, skipping, refusing changed configs, overwrite, resume."""

import json
import subprocess
import sys

import pytest

from wmdagger_jax import config as wm_config
from wmdagger_jax import pipeline

import importlib.util, pathlib

ROOT = pathlib.Path(__file__).resolve().parents[1]


def load_config(arg="tiny"):
  spec = importlib.util.spec_from_file_location("push_cfg", ROOT / "configs" / "push.py")
  mod = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(mod)
  return mod.get_config(arg)


class Calls:
  def __init__(self):
    self.log = []


def make_specs(calls, fail_in=None):
  """Two small stages standing in for collect -> tokenizer: each writes a file from its config."""
  def collect(ctx):
    calls.log.append("collect")
    n = ctx.config.data.num_demos
    part = ctx.out_dir / "part0.txt"
    if not part.exists():
      part.write_text("first half")
    elif fail_in == "collect-resume":
      calls.log.append("resumed-with-part0")
    if fail_in == "collect":
      raise RuntimeError("killed mid-stage")
    (ctx.out_dir / "demos.txt").write_text(str(n))
    return {"num_demos": n}

  def tokenizer(ctx):
    calls.log.append("tokenizer")
    src = (ctx.input_dir("collect") / "demos.txt").read_text()
    (ctx.out_dir / "tok.txt").write_text(src + f" steps={ctx.config.tokenizer.steps}")
    return {"steps": ctx.config.tokenizer.steps}

  return {
      "collect": pipeline.StageSpec("collect", collect, ("seed", "sim", "data"), ()),
      "tokenizer": pipeline.StageSpec("tokenizer", tokenizer, ("seed", "tokenizer"), ("collect",)),
  }


def run(cfg, workdir, calls, **kw):
  lines = []
  out = pipeline.run(cfg, workdir, specs=make_specs(calls, **kw), echo=lines.append)
  return out, lines


def test_stages_run_in_order_then_are_skipped(tmp_path):
  calls = Calls()
  cfg = load_config()
  out, lines = run(cfg, tmp_path, calls)
  assert out["collect"] == "done" and out["tokenizer"] == "done"
  assert out["world_model"] == "not built"
  assert any("not built yet" in l and "world_model" in l for l in lines)
  marker = json.loads((tmp_path / "tokenizer" / "_stage.json").read_text())
  assert marker["config"]["tokenizer"]["steps"] == cfg.tokenizer.steps
  assert (tmp_path / "tokenizer" / "tok.txt").read_text() == f"{cfg.data.num_demos} steps={cfg.tokenizer.steps}"
  assert not (tmp_path / "collect.partial").exists()
  calls.log.clear()
  out, _ = run(cfg, tmp_path, calls)
  assert out["collect"] == "skipped" and out["tokenizer"] == "skipped" and calls.log == []
  assert (tmp_path / "logs" / "metrics.jsonl").exists()


def test_changed_config_is_refused_naming_the_key_then_overwritten(tmp_path):
  calls = Calls()
  cfg = load_config()
  run(cfg, tmp_path, calls)
  cfg2 = load_config()
  cfg2.unlock()
  cfg2.tokenizer.steps = 700
  with pytest.raises(pipeline.StageError, match=r"tokenizer\.steps|steps: 300 -> 700"):
    run(cfg2, tmp_path, calls)
  cfg3 = load_config()
  cfg3.unlock()
  cfg3.data.num_demos = 7
  with pytest.raises(pipeline.StageError, match=r"data\.num_demos: 5 -> 7") as err:
    run(cfg3, tmp_path, calls)
  # only the changed key: the tuple sim.image_size, read back from JSON as a list, is no change
  assert "image_size" not in str(err.value) and str(err.value).count(" -> ") == 1, str(err.value)
  assert (tmp_path / "tokenizer" / "tok.txt").read_text().endswith("steps=300")  # untouched
  cfg2.run.overwrite = True
  calls.log.clear()
  out, _ = run(cfg2, tmp_path, calls)
  assert out == {**out, "collect": "skipped", "tokenizer": "done"} and calls.log == ["tokenizer"]
  assert (tmp_path / "tokenizer" / "tok.txt").read_text().endswith("steps=700")


def test_upstream_change_invalidates_downstream(tmp_path):
  calls = Calls()
  run(load_config(), tmp_path, calls)
  cfg = load_config()
  cfg.unlock()
  cfg.data.num_demos = 2
  with pytest.raises(pipeline.StageError, match="collect"):
    run(cfg, tmp_path, calls)
  cfg.run.overwrite = True
  calls.log.clear()
  run(cfg, tmp_path, calls)
  assert calls.log == ["collect", "tokenizer"]
  assert (tmp_path / "tokenizer" / "tok.txt").read_text().startswith("2 ")


def test_interrupted_stage_resumes_from_its_partial_outputs(tmp_path):
  calls = Calls()
  cfg = load_config()
  with pytest.raises(RuntimeError, match="killed"):
    run(cfg, tmp_path, calls, fail_in="collect")
  assert (tmp_path / "collect.partial" / "part0.txt").exists()
  assert not (tmp_path / "collect").exists()  # never marked complete
  calls.log.clear()
  out, lines = run(cfg, tmp_path, calls, fail_in="collect-resume")
  assert "resumed-with-part0" in calls.log and out["collect"] == "done"
  assert any("resuming" in l for l in lines)
  # a partial run of another config is refused unless overwrite
  with pytest.raises(RuntimeError):
    run(cfg, tmp_path / "b", calls, fail_in="collect")
  cfg2 = load_config()
  cfg2.unlock()
  cfg2.data.num_demos = 3
  with pytest.raises(pipeline.StageError, match="interrupted run"):
    run(cfg2, tmp_path / "b", calls)


def test_stage_selection_and_missing_dependency(tmp_path):
  calls = Calls()
  cfg = load_config()
  cfg.unlock()
  cfg.run.stages = "tokenizer"
  with pytest.raises(pipeline.StageError, match=r"needs \['collect'\]"):
    run(cfg, tmp_path, calls)
  cfg.run.stages = "collect"
  out, _ = run(cfg, tmp_path, calls)
  assert out["collect"] == "done" and out["tokenizer"] == "not selected"
  cfg.run.stages = "tokenizer"
  out, _ = run(cfg, tmp_path, calls)
  assert out["tokenizer"] == "done"


@pytest.mark.parametrize("path,value,match", [
    ("policy.horizon", -1, r"policy\.horizon=-1 is invalid: expected a positive integer"),
    ("synthesis.min_angle_deg", 200.0, r"synthesis\.min_angle_deg=200\.0 is invalid: expected a number in \[0\.0, 180\.0\]"),
    ("filter.threshold", "median", r"filter\.threshold='median' is invalid"),
    ("eval.methods", "bc,magic", r"eval\.methods='bc,magic' is invalid"),
    ("run.stages", "collect,train", r"run\.stages"),
    ("synthesis.workspace", "0,0,0,1,1", r"synthesis\.workspace='0,0,0,1,1' is invalid: expected 'sim', 'none' or six"),
    ("synthesis.workspace", "0,0,0.5,1,1,0.2", r"synthesis\.workspace=.* x0 < x1, y0 < y1, z0 < z1"),
    ("world_model.condition_source", "next_pose", r"world_model\.condition_source='next_pose' is invalid: expected one of 'pose', 'action'"),
])
def test_impossible_values_are_named(path, value, match):
  cfg = load_config()
  cfg.unlock()
  sec, key = path.split(".")
  cfg[sec][key] = value
  with pytest.raises(wm_config.ConfigError, match=match):
    wm_config.validate_config(cfg)


def test_relations_wrong_types_and_unknown_keys():
  cfg = load_config()
  cfg.unlock()
  cfg.policy.execute_steps = 99
  with pytest.raises(wm_config.ConfigError, match="execute_steps must be <= policy.horizon"):
    wm_config.validate_config(cfg)
  d = load_config().to_dict()
  d["policy"]["horizn"] = 3
  d["world_model"]["depth"] = "four"
  with pytest.raises(wm_config.ConfigError) as e:
    wm_config.validate_config(d)
  assert "unknown config key policy.horizn" in str(e.value)
  assert "world_model.depth has type str, expected int" in str(e.value)


def _cli(*args, cwd):
  return subprocess.run([sys.executable, "-m", "wmdagger_jax.train", *args], cwd=cwd, capture_output=True,
                        text=True, timeout=300)


def test_cli_rejects_bad_flags_before_any_work(tmp_path):
  r = _cli("--config", str(ROOT / "configs/push.py:tiny"), "--config.policy.horizon=-3",
           "--workdir", str(tmp_path / "w"), cwd=ROOT)
  assert r.returncode != 0 and "policy.horizon=-3 is invalid" in r.stderr
  r = _cli("--config", str(ROOT / "configs/push.py:tiny"), "--config.policy.horizonn=3",
           "--workdir", str(tmp_path / "w"), cwd=ROOT)
  assert r.returncode != 0 and "horizonn" in r.stderr
  r = _cli("--config", str(ROOT / "configs/push.py:huge"), "--workdir", str(tmp_path / "w"), cwd=ROOT)
  assert r.returncode != 0 and "unknown config variant 'huge'" in r.stderr
  assert not (tmp_path / "w").exists()


def test_world_model_window_sizes_do_not_invalidate_collect_or_the_tokenizer():
  """The real stages' fingerprints: collect and the tokenizer depend only on the keys they read, so a
  world-model sweep over its window sizes or condition shares them; the world model does not."""
  specs = pipeline.registered_stages()
  cfg = load_config("tiny")
  base = pipeline.fingerprints(cfg, specs)
  other_shift = "unit" if cfg.world_model.ray_shift == "raw" else "raw"
  for key, value in (("data.future_frames", 8), ("data.context_frames", 3), ("world_model.ray_shift", other_shift)):
    other = cfg.copy_and_resolve_references()
    sec, name = key.split(".")
    other[sec][name] = value
    fps = pipeline.fingerprints(other, specs)
    assert fps["collect"] == base["collect"] and fps["tokenizer"] == base["tokenizer"], key
    assert fps["world_model"] != base["world_model"], key
  other = cfg.copy_and_resolve_references()
  other.data.play_hold_orientation = 0.0 if cfg.data.play_hold_orientation else 0.5  # collect reads it
  assert pipeline.fingerprints(other, specs)["tokenizer"] != base["tokenizer"]


def test_a_key_at_its_inert_value_keeps_the_fingerprints_of_runs_made_before_it():
  """eval.objects, world_model.context_noise, world_model.target, policy.image_roundtrip,
  tokenizer.kind, filter.groups, filter.phase_bins, data.demo_selection, synthesis.guidance,
  synthesis.recovery_frames, synthesis.draws, data.play_object_fraction, data.table_plane_z and
  world_model.reproject_condition, filter.reproject_views and policy.ablation_ground_truth (added after
  runs existed; inert 'same', 0, 'frame', False, 'vae', 'none', 4, 'first', 0, 'rollout', 1, 0.6, 0, False,
  1 and True): a config
  without them, as an earlier run's, and one with them at those values fingerprint every stage alike,
  the saved section omits it, and another value changes only the stages from the first that reads the
  key on (eval.objects: evaluate; policy.image_roundtrip: policy; synthesis.guidance: synthesize;
  data.play_object_fraction: every stage)."""
  specs = pipeline.registered_stages()
  cfg = wm_config.base_config("pick_place", "tiny")
  assert wm_config.keys.inert_values() == {"eval.objects": "same", "world_model.context_noise": 0.0,
                                           "world_model.target": "frame", "policy.image_roundtrip": False,
                                           "policy.roundtrip_augment": False,
                                           "tokenizer.kind": "vae", "filter.groups": "none", "filter.phase_bins": 4,
                                           "data.demo_selection": "first", "synthesis.guidance": 0.0,
                                           "synthesis.recovery_frames": "rollout", "synthesis.draws": 1,
                                           "data.play_object_fraction": 0.6, "data.table_plane_z": 0.0,
                                           "world_model.reproject_condition": False, "filter.reproject_views": 1,
                                           "policy.ablation_ground_truth": True}
  assert cfg.eval.objects == "same" and cfg.world_model.context_noise == 0.0 and cfg.world_model.target == "frame"
  before = cfg.copy_and_resolve_references()
  before.unlock()
  del before.eval["objects"]
  del before.world_model["context_noise"]
  del before.world_model["target"]
  del before.policy["image_roundtrip"]
  del before.policy["roundtrip_augment"]
  del before.tokenizer["kind"]
  del before.filter["groups"]
  del before.filter["phase_bins"]
  del before.synthesis["guidance"]
  del before.synthesis["recovery_frames"]
  del before.synthesis["draws"]
  del before.data["demo_selection"]  # single keys of collect's sections (stages/collect.py COLLECT_KEYS)
  del before.data["play_object_fraction"]
  del before.data["table_plane_z"]
  del before.world_model["reproject_condition"]
  del before.filter["reproject_views"]
  del before.policy["ablation_ground_truth"]
  assert "objects" not in before.eval and "context_noise" not in before.world_model
  assert pipeline.fingerprints(before, specs) == pipeline.fingerprints(cfg, specs)
  assert "objects" not in pipeline._section_values(cfg, specs["evaluate"])["eval"]
  unseen = cfg.copy_and_resolve_references()
  unseen.eval.objects = "unseen"
  a, b = pipeline.fingerprints(cfg, specs), pipeline.fingerprints(unseen, specs)
  assert {s for s in a if a[s] != b[s]} == {"evaluate", "report"}
  assert pipeline._section_values(unseen, specs["evaluate"])["eval"]["objects"] == "unseen"
  for key, value in (("image_roundtrip", True), ("roundtrip_augment", True), ("ablation_ground_truth", False)):
    rt = cfg.copy_and_resolve_references()
    rt.policy[key] = value
    a, b = pipeline.fingerprints(cfg, specs), pipeline.fingerprints(rt, specs)
    assert {s for s in a if a[s] != b[s]} == {"policy", "evaluate", "report"}
  assert "data.demo_selection" not in pipeline._section_values(cfg, specs["collect"])
  spread = cfg.copy_and_resolve_references()
  spread.data.demo_selection = "spread"
  a, b = pipeline.fingerprints(cfg, specs), pipeline.fingerprints(spread, specs)
  assert {s for s in a if a[s] != b[s]} == set(a)  # other demos: every stage from collect on
  assert pipeline._section_values(spread, specs["collect"])["data.demo_selection"] == "spread"
  calm = cfg.copy_and_resolve_references()
  calm.data.play_object_fraction = 0.2
  a, b = pipeline.fingerprints(cfg, specs), pipeline.fingerprints(calm, specs)
  assert {s for s in a if a[s] != b[s]} == set(a)  # other play data: every stage from collect on
  px = cfg.copy_and_resolve_references()
  px.tokenizer.kind = "pixels"
  a, b = pipeline.fingerprints(cfg, specs), pipeline.fingerprints(px, specs)
  assert {s for s in a if a[s] != b[s]} == set(a) - {"collect"}  # the tokenizer and everything after it
  grouped = cfg.copy_and_resolve_references()
  grouped.filter.groups = "phase"
  a, b = pipeline.fingerprints(cfg, specs), pipeline.fingerprints(grouped, specs)
  assert {s for s in a if a[s] != b[s]} == {"filter", "policy", "evaluate", "report"}
  views = cfg.copy_and_resolve_references()
  views.filter.reproject_views = 5  # the reprojection only: the world model and its synthesis are kept
  a, b = pipeline.fingerprints(cfg, specs), pipeline.fingerprints(views, specs)
  assert {s for s in a if a[s] != b[s]} == {"filter", "policy", "evaluate", "report"}
  guided = cfg.copy_and_resolve_references()
  guided.world_model.cond_dropout = 0.1  # (a world model that can be guided: its own fingerprint)
  strong = guided.copy_and_resolve_references()
  strong.synthesis.guidance = 2.0  # sampling only: the world model is not trained again
  a, b = pipeline.fingerprints(guided, specs), pipeline.fingerprints(strong, specs)
  assert {s for s in a if a[s] != b[s]} == {"synthesize", "filter", "policy", "evaluate", "report"}
  mirrored = cfg.copy_and_resolve_references()
  mirrored.synthesis.recovery_frames = "mirror"
  a, b = pipeline.fingerprints(cfg, specs), pipeline.fingerprints(mirrored, specs)
  assert {s for s in a if a[s] != b[s]} == {"synthesize", "filter", "policy", "evaluate", "report"}


def test_compilation_cache_opens_under_the_workdir_only_when_stages_run(tmp_path, monkeypatch):
  """run.compilation_cache, a relative path: the directory under the workdir is handed to
  parallel.use_compilation_cache when stages run, and not when every stage is skipped."""
  from wmdagger_jax import parallel
  opened = []
  monkeypatch.setattr(parallel, "use_compilation_cache", lambda p: opened.append(p) or str(p))
  cfg = load_config()
  cfg.unlock()
  cfg.run.compilation_cache = "cc"
  cfg.lock()
  calls = Calls()
  _, lines = run(cfg, tmp_path, calls)
  assert opened == [tmp_path / "cc"] and f"compilation cache: {tmp_path / 'cc'}" in lines
  run(cfg, tmp_path, calls)  # all skipped: nothing compiles, the cache is not touched
  assert opened == [tmp_path / "cc"]


def test_a_stage_record_counts_what_the_stage_compiled(tmp_path):
  """The completion record's `compile` (profiling.compile_stats around the stage) counts the programs
  the stage compiled, by hand here: a fresh jitted function on two shapes; the echo line says so."""
  import jax
  import jax.numpy as jnp
  import numpy as np

  def collect(ctx):
    f = jax.jit(lambda x: jnp.sin(x) * 2.0 + x)
    for n in (5, 6, 5):
      f(np.ones(n, np.float32)).block_until_ready()
    (ctx.out_dir / "demos.txt").write_text("x")
    return {}

  specs = {"collect": pipeline.StageSpec("collect", collect, ("seed", "sim", "data"), ())}
  lines = []
  cfg = load_config()
  pipeline.run(cfg, tmp_path, specs=specs, echo=lines.append)
  rec = json.loads((tmp_path / "collect" / "_stage.json").read_text())
  assert rec["compile"]["programs"] == 2 and rec["compile"]["compile_seconds"] > 0
  assert any(l.startswith("[collect] done") and "2 programs" in l and "most in jit(<lambda>): 2 for" in l
             for l in lines), lines
  assert rec["compile"]["slowest"][0]["fun"] == "jit(<lambda>)" and rec["compile"]["slowest"][0]["programs"] == 2
