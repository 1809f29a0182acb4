"""An interrupted per-method stage (policy, evaluate) resumed with another eval.methods: the methods
it finished that are still listed are kept (neither trained nor evaluated again), the new ones run,
and any other change to the stage's config is still refused, naming the key.

Drives the real policy and evaluate stages over the synthetic upstream run of test_pipeline_tiny.py
(ray-cast plane scene), with its open-loop harness in place of the simulator's."""

import json
import os

import pytest

from test_pipeline_tiny import _upstream_specs, open_loop_harness
from policy_cases import tiny_config

from wmdagger_jax import parallel, pipeline


def _params_inodes(d):
  return sorted(p.stat().st_ino for p in (d / "params").rglob("*") if p.is_file())


def _tiny_run(tmp_path, monkeypatch, methods: str, stages: tuple[str, ...]):
  """The tiny config over the synthetic upstream run, with the real `stages`; the policies trained and
  evaluated are recorded in `calls` (training the method named in calls["kill"] raises)."""
  from wmdagger_jax.stages import evaluate as eval_stage
  from wmdagger_jax.training import policy as policy_training
  up, made = _upstream_specs(tmp_path)
  specs = {**{k: v for k, v in pipeline.registered_stages().items() if k in stages}, **up}
  cfg = tiny_config(steps=30)
  cfg.synthesis.update(continuation_steps=3, shard_size=64)
  cfg.eval.update(methods=methods, num_episodes=8, num_videos=1)
  cfg.run.update(stages=",".join(("collect", "synthesize", "filter") + stages), progress=False)
  calls = {"trained": [], "evaluated": []}
  real_train = policy_training.train_policy

  def train(eps, out_dir, *a, **kw):
    calls["trained"].append(out_dir.name)
    if out_dir.name == calls.get("kill"):
      raise RuntimeError("killed mid-stage")
    return real_train(eps, out_dir, *a, **kw)

  monkeypatch.setattr(policy_training, "train_policy", train)
  monkeypatch.setattr(eval_stage, "sim_harness", lambda config, progress=None: (
      lambda policy, **kw: calls["evaluated"].append(policy.meta["method"]) or open_loop_harness(made["run"][0])(policy, **kw)))
  return cfg, specs, calls


@pytest.fixture
def interrupted(tmp_path, monkeypatch):
  """A run of bc,wm_dagger killed while training wm_dagger: bc's policy is finished in policy.partial."""
  cfg, specs, calls = _tiny_run(tmp_path, monkeypatch, "bc,wm_dagger", ("policy", "evaluate"))
  calls["kill"] = "wm_dagger"
  with pytest.raises(RuntimeError, match="killed"):
    pipeline.run(cfg, tmp_path, specs=specs, echo=lambda m: None)
  calls["kill"] = None
  return cfg, specs, calls, tmp_path


def test_resumed_with_other_methods_keeps_the_finished_ones(interrupted):
  cfg, specs, calls, wd = interrupted
  partial = wd / "policy.partial"
  assert (partial / "bc" / "policy.json").exists() and not (partial / "wm_dagger" / "policy.json").exists()
  started = json.loads((partial / "_started.json").read_text())
  assert set(started["method_fingerprints"]) == {"bc", "wm_dagger"}
  bc = _params_inodes(partial / "bc")
  calls["trained"].clear()
  cfg2 = cfg.copy_and_resolve_references()
  cfg2.eval.methods = "bc,oracle_wm"  # no run.overwrite: the interrupted run is resumed, not replaced
  lines = []
  res = pipeline.run(cfg2, wd, specs=specs, echo=lines.append)
  assert res["policy"] == res["evaluate"] == "done"
  assert calls["trained"] == ["oracle_wm"]  # bc kept, wm_dagger no longer listed
  assert _params_inodes(wd / "policy" / "bc") == bc  # the very files trained before the interrupt
  assert any("resuming the interrupted run started with eval.methods='bc,wm_dagger'" in l for l in lines)
  methods = json.loads((wd / "policy" / "methods.json").read_text())
  assert set(methods) == {"bc", "oracle_wm"}
  # the completion record is that of the new list: re-running skips; the old list would need overwrite
  assert json.loads((wd / "policy" / "_stage.json").read_text())["fingerprint"] == \
      pipeline.fingerprints(cfg2, specs)["policy"]
  assert set(pipeline.run(cfg2, wd, specs=specs, echo=lambda m: None).values()) <= {"skipped", "not selected"}
  assert sorted(calls["evaluated"]) == ["bc", "oracle_wm"]
  results = json.loads((wd / "evaluate" / "results.json").read_text())["methods"]
  assert set(results) == {"bc", "oracle_wm"} and all(len(r["success"]) == 8 for r in results.values())


def test_other_changes_to_an_interrupted_per_method_stage_are_still_refused(interrupted):
  cfg, specs, calls, wd = interrupted
  cfg2 = cfg.copy_and_resolve_references()
  cfg2.eval.methods, cfg2.policy.steps = "bc,oracle_wm", 40
  with pytest.raises(pipeline.StageError, match=r"interrupted run .* different config:\n.*\n    policy.steps: 30 -> 40\n"):
    pipeline.run(cfg2, wd, specs=specs, echo=lambda m: None)
  # an edited start record is not trusted: a method's fingerprint changed by hand is refused
  started = wd / "policy.partial" / "_started.json"
  rec = json.loads(started.read_text())
  rec["method_fingerprints"]["bc"] = "0" * 16
  started.write_text(json.dumps(rec))
  cfg3 = cfg.copy_and_resolve_references()
  cfg3.eval.methods = "bc"
  with pytest.raises(pipeline.StageError, match="eval.methods: 'bc,wm_dagger' -> 'bc'"):
    pipeline.run(cfg3, wd, specs=specs, echo=lambda m: None)
  assert calls["trained"] == ["bc", "wm_dagger"]  # nothing ran after the interrupt
  # overwrite discards the interrupted run, as before
  cfg3.run.overwrite = True
  calls["trained"].clear()
  assert pipeline.run(cfg3, wd, specs=specs, echo=lambda m: None)["policy"] == "done"
  assert calls["trained"] == ["bc"]


def test_an_evaluation_record_counts_as_done_only_under_its_policy_key(tmp_path):
  from wmdagger_jax.stages import evaluate as eval_stage
  cfg = tiny_config()
  cfg.eval.update(methods="bc", num_episodes=4, num_videos=0)
  out = tmp_path / "evaluate"
  (out / "methods").mkdir(parents=True)
  stale = {"success": [True] * 4, "length": [1] * 4, "reuse_key": "old"}
  (out / "methods" / "bc.json").write_text(json.dumps(stale))
  seen = []

  class P:
    meta = {"method": "bc"}

  def harness(policy, *, num_episodes, seed, batch_size, num_videos):
    seen.append(num_episodes)
    return {"success": [False] * num_episodes, "length": [3] * num_episodes}

  import wmdagger_jax.training.policy as policy_lib
  (tmp_path / "policy" / "bc").mkdir(parents=True)
  (tmp_path / "policy" / "bc" / policy_lib.META_FILE).write_text("{}")
  orig = policy_lib.load_policy
  try:
    policy_lib.load_policy = lambda d: P()
    res = eval_stage.evaluate_methods(cfg, tmp_path / "policy", out, harness, reuse_key=lambda m: "new")
  finally:
    policy_lib.load_policy = orig
  assert seen == [4] and res["methods"]["bc"]["success"] == [False] * 4  # evaluated again, not the stale record
  assert json.loads((out / "methods" / "bc.json").read_text())["reuse_key"] == "new"
  # under its own key the record is taken as done: no harness call
  res = eval_stage.evaluate_methods(cfg, tmp_path / "policy", out, harness, reuse_key=lambda m: "new")
  assert seen == [4] and res["methods"]["bc"]["length"] == [3] * 4


@pytest.fixture
def completed(tmp_path, monkeypatch):
  """A finished run of bc alone: policy, evaluate and report complete."""
  cfg, specs, calls = _tiny_run(tmp_path, monkeypatch, "bc", ("policy", "evaluate", "report"))
  assert pipeline.run(cfg, tmp_path, specs=specs, echo=lambda m: None)["report"] == "done"
  assert calls == {"trained": ["bc"], "evaluated": ["bc"]}
  calls["trained"].clear(), calls["evaluated"].clear()
  return cfg, specs, calls, tmp_path


def test_a_completed_run_extended_with_a_method_keeps_the_finished_ones(completed):
  cfg, specs, calls, wd = completed
  bc = _params_inodes(wd / "policy" / "bc")
  bc_eval = (wd / "evaluate" / "methods" / "bc.json").read_bytes()
  cfg2 = cfg.copy_and_resolve_references()
  cfg2.eval.methods = "bc,oracle_wm"  # no run.overwrite
  lines = []
  res = pipeline.run(cfg2, wd, specs=specs, echo=lines.append)
  assert [res[s] for s in ("collect", "synthesize", "filter")] == ["skipped"] * 3
  assert [res[s] for s in ("policy", "evaluate", "report")] == ["done"] * 3
  assert calls == {"trained": ["oracle_wm"], "evaluated": ["oracle_wm"]}
  assert _params_inodes(wd / "policy" / "bc") == bc  # the very files of the first run
  assert (wd / "evaluate" / "methods" / "bc.json").read_bytes() == bc_eval
  assert any("[policy] extending the completed run started with eval.methods='bc'" in l for l in lines)
  assert not any(p.name.endswith((".partial", ".old")) for p in wd.iterdir())
  fps = pipeline.fingerprints(cfg2, specs)
  for s in ("policy", "evaluate", "report"):  # each completed under the new list's fingerprint
    assert json.loads((wd / s / "_stage.json").read_text())["fingerprint"] == fps[s]
  assert set(json.loads((wd / "evaluate" / "results.json").read_text())["methods"]) == {"bc", "oracle_wm"}
  assert set(json.loads((wd / "report.json").read_text())["methods"]) == {"bc", "oracle_wm"}
  assert set(pipeline.run(cfg2, wd, specs=specs, echo=lambda m: None).values()) <= {"skipped", "not selected"}
  # and back to bc alone: nothing is trained or evaluated again (oracle_wm's outputs stay in the stage)
  res = pipeline.run(cfg, wd, specs=specs, echo=lambda m: None)
  assert res["policy"] == res["evaluate"] == res["report"] == "done" and calls["trained"] == ["oracle_wm"]
  assert set(json.loads((wd / "report.json").read_text())["methods"]) == {"bc"}


def test_a_completed_run_with_another_change_is_still_refused(completed):
  cfg, specs, calls, wd = completed
  before = {s: (wd / s / "_stage.json").read_bytes() for s in ("policy", "evaluate", "report")}
  cfg2 = cfg.copy_and_resolve_references()
  cfg2.eval.methods, cfg2.policy.steps = "bc,oracle_wm", 40
  with pytest.raises(pipeline.StageError, match=r"'policy' .* completed with a different config:[\s\S]*policy.steps: 30 -> 40"):
    pipeline.run(cfg2, wd, specs=specs, echo=lambda m: None)
  # eval.num_episodes is the evaluation's own key: the policy stage extends, the evaluate stage refuses
  cfg3 = cfg.copy_and_resolve_references()
  cfg3.eval.methods, cfg3.eval.num_episodes = "bc,oracle_wm", 4
  with pytest.raises(pipeline.StageError, match=r"'evaluate' .* completed with a different config:[\s\S]*eval.num_episodes: 8 -> 4"):
    pipeline.run(cfg3, wd, specs=specs, echo=lambda m: None)
  assert calls["trained"] == [] and before == {s: (wd / s / "_stage.json").read_bytes() for s in before}
  assert not (wd / "policy.partial").exists()  # refused in the plan, before anything was renamed


def test_a_kill_between_reopening_and_its_record_removal_is_resumed_either_way(completed):
  cfg, specs, calls, wd = completed
  os.replace(wd / "policy", wd / "policy.partial")  # what _run_stage does first; killed before the unlink
  # the old list: the stage is complete again by the rename alone
  lines = []
  res = pipeline.run(cfg, wd, specs=specs, echo=lines.append)
  assert res["policy"] == "done" and calls["trained"] == [] and res["evaluate"] == "skipped"
  assert any("completed before an interrupt: moving it into place" in l for l in lines)
  # the new list: resumed as the interrupted run it is, bc kept
  os.replace(wd / "policy", wd / "policy.partial")
  cfg2 = cfg.copy_and_resolve_references()
  cfg2.eval.methods = "bc,oracle_wm"
  res = pipeline.run(cfg2, wd, specs=specs, echo=lambda m: None)
  assert res["report"] == "done" and calls["trained"] == ["oracle_wm"]


def test_a_linked_completed_stage_is_not_reopened(completed):
  cfg, specs, calls, wd = completed
  base = wd.parent / "base_policy"
  os.replace(wd / "policy", base)
  (wd / "policy").symlink_to(base)  # as a sweep's cell links a stage of its base run
  cfg2 = cfg.copy_and_resolve_references()
  cfg2.eval.methods = "bc,oracle_wm"
  with pytest.raises(pipeline.StageError, match="completed with a different config"):
    pipeline.run(cfg2, wd, specs=specs, echo=lambda m: None)
  assert (wd / "policy").is_symlink() and (base / "_stage.json").exists() and calls["trained"] == []


def test_every_process_waits_until_the_main_one_has_reopened_the_stage(completed, monkeypatch):
  """The barrier at a stage's start comes after the main process's rename (what the other processes of
  a multi-process run then read is the reopened directory with the methods it finished)."""
  cfg, specs, calls, wd = completed
  seen = {}
  monkeypatch.setattr(parallel, "sync_processes", lambda tag: seen.setdefault(tag, (
      (wd / "policy.partial" / "bc" / "policy.json").exists(), (wd / "policy").exists(),
      (wd / "policy.partial" / "_stage.json").exists())))
  cfg2 = cfg.copy_and_resolve_references()
  cfg2.eval.methods = "bc,oracle_wm"
  pipeline.run(cfg2, wd, specs=specs, echo=lambda m: None)
  assert list(seen) == ["stage_open_policy", "stage_open_evaluate", "stage_open_report"]
  assert seen["stage_open_policy"] == (True, False, False)  # reopened, its old completion record gone
