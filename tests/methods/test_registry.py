"""The methods registry (methods/): every method declared once with its label, tasks and builder; the
config's default methods and the report's tables follow it; a method refuses the tasks it does not
support."""

import pytest

from wmdagger_jax import config as wm_config
from wmdagger_jax import methods
from wmdagger_jax.sim import tasks as sim_tasks


def test_state_labeller_tasks_are_those_with_a_state_phase():
  have = tuple(t for t in sim_tasks.TASKS if hasattr(sim_tasks.get_task(t), "expert_phase"))
  assert have == sim_tasks.state_labeller_tasks() == methods.get("dagger_oracle").tasks
  c = wm_config.base_config()
  c.sim.task, c.eval.methods = "fold", "bc,dagger_oracle"
  with pytest.raises(wm_config.ConfigError, match="dagger_oracle needs a task"):
    wm_config.validate_config(c)
  c.eval.methods = "bc,wm_dagger"
  wm_config.validate_config(c)


def test_the_registry_orders_the_tables_and_the_defaults():
  assert methods.in_table("main") == ("bc", "dmd", "wm_dagger", "dagger_oracle", "oracle_wm")
  assert methods.in_table("ablation") == ("wm_dagger", "wm_dagger_no_play", "wm_dagger_no_filter", "wm_dagger_no_dir")
  assert methods.in_table("diagnostic") == ("wm_dagger_phase_filter", "wm_dagger_reproject",
                                            "wm_dagger_reproject_no_filter", "oracle_wm_roundtrip", "copy_pivot",
                                            "reproject_pivot", "oracle_wm_kept")
  for task in sim_tasks.TASKS:  # every method of the tables the task supports; no diagnostics
    want = [m.name for m in methods.REGISTRY.values() if m.table != "diagnostic" and task in m.tasks]
    assert methods.default_methods(task).split(",") == want
    assert wm_config.base_config(task).eval.methods == methods.default_methods(task)
  assert "dagger_oracle" not in methods.default_methods("fold")


def test_each_method_declares_what_the_rest_reads():
  for name, m in methods.REGISTRY.items():
    assert m.name == name and m.label and m.help and callable(m.build) and m.tasks
    assert all(key.split(".")[0] in wm_config.SECTIONS for key in m.overrides)  # dotted config keys
  assert methods.label("wm_dagger") == "WM-DAgger (ours)" and methods.label("not_a_method") == "not_a_method"
  with pytest.raises(ValueError, match="unknown method 'nope'"):
    methods.get("nope")
  with pytest.raises(ValueError, match="table"):
    methods.Method("x", label="x", help="x", table="appendix", build=lambda inputs: ([], {}))
  with pytest.raises(ValueError, match="ablates"):
    methods.Method("x", label="x", help="x", table="ablation", build=lambda inputs: ([], {}))
  with pytest.raises(ValueError, match="nested run"):
    methods.Method("x", label="x", help="x", table="main", build=lambda inputs: ([], {}),
                   overrides={"synthesis.min_angle_deg": 0.0}, reads=("collect",))
  # the methods trained on the demos alone (and the expert's labels) declare it: their policies are
  # reused whatever the world model, the synthesis or the filter do
  assert {n for n, m in methods.REGISTRY.items() if m.reads == ("collect",)} == {"bc", "dagger_oracle"}


def test_a_methods_reuse_key_covers_the_stages_it_reads(monkeypatch):
  from wmdagger_jax import pipeline
  cfg = wm_config.base_config("push", "tiny")
  other = cfg.copy_and_resolve_references()
  other.synthesis.num_samples += 1  # synthesize, filter change; collect does not
  for stage in ("policy", "evaluate"):
    key = lambda c, m: pipeline.method_fingerprint(c, stage, m)  # noqa: E731
    assert key(cfg, "bc") == key(other, "bc")
    assert key(cfg, "wm_dagger") != key(other, "wm_dagger")
    assert key(cfg, "bc") != key(cfg, "wm_dagger")
  # with policy.image_roundtrip every policy's images go through the tokenizer: BC's key covers it too
  # (and with policy.roundtrip_augment: the demos' round-tripped copies)
  tok = cfg.copy_and_resolve_references()
  tok.tokenizer.steps += 1
  for option in ("image_roundtrip", "roundtrip_augment"):
    rt = cfg.copy_and_resolve_references()
    rt.policy[option] = True
    rt_tok = rt.copy_and_resolve_references()
    rt_tok.tokenizer.steps += 1
    for stage in ("policy", "evaluate"):
      key = lambda c: pipeline.method_fingerprint(c, stage, "bc")  # noqa: E731
      assert key(tok) == key(cfg)
      assert key(rt) != key(cfg) and key(rt_tok) != key(rt)
  bad = methods.Method("nope_reader", label="x", help="x", table="main", build=lambda inputs: ([], {}), reads=("nope",))
  monkeypatch.setitem(methods.REGISTRY, bad.name, bad)
  with pytest.raises(ValueError, match=r"reads=\('nope',\) names unknown stages \['nope'\]"):
    pipeline.method_fingerprint(cfg, "policy", "nope_reader")


def test_the_phase_filter_row_recomputes_only_the_filter():
  """wm_dagger_phase_filter's nested run (stages/policy.variant_config): its config validates, and of
  the stages it links from the run (collect .. synthesize: stages/policy.SHARED_STAGES) none changes its
  fingerprint; the filter's does, and its filter thresholds per phase at the 10 % quantile."""
  from wmdagger_jax import pipeline
  from wmdagger_jax.stages import policy as policy_stage
  cfg = wm_config.base_config("push", "tiny")
  var = policy_stage.variant_config(cfg, methods.get("wm_dagger_phase_filter"))
  wm_config.validate_config(var)
  assert (var.filter.groups, var.filter.threshold, var.filter.quantile) == ("phase", "quantile", 0.1)
  specs = pipeline.registered_stages()
  a, b = pipeline.fingerprints(cfg, specs), pipeline.fingerprints(var, specs)
  assert all(a[s] == b[s] for s in policy_stage.SHARED_STAGES) and a["filter"] != b["filter"]


def test_ablations_without_the_replay_change_only_what_they_recompute():
  """policy.ablation_ground_truth=False: w/o Dir.'s and w/o Play's nested runs, which synthesise their own
  clips, do so without the simulator's replay and keep every other key of the run's config; the phase
  filter's, which links the run's synthesize stage, keeps the replay (and so the link); at the default
  each nested run replays as the run does."""
  from wmdagger_jax import pipeline
  from wmdagger_jax.stages import policy as policy_stage
  cfg = wm_config.base_config("push", "tiny")
  specs = pipeline.registered_stages()
  off = cfg.copy_and_resolve_references()
  off.policy.ablation_ground_truth = False
  run_fps = pipeline.fingerprints(off, specs)
  for name in ("wm_dagger_no_dir", "wm_dagger_no_play", "wm_dagger_phase_filter"):
    method = methods.get(name)
    assert policy_stage.variant_config(cfg, method).synthesis.ground_truth  # the default: as the run
    var = policy_stage.variant_config(off, method)
    wm_config.validate_config(var)
    recomputes = pipeline.fingerprints(policy_stage.variant_config(cfg, method), specs)["synthesize"] != \
        pipeline.fingerprints(cfg, specs)["synthesize"]
    assert var.synthesis.ground_truth == (not recomputes), name
    assert recomputes == (name != "wm_dagger_phase_filter")
    flat, want = wm_config.flatten(var.to_dict()), wm_config.flatten(off.to_dict())
    changed = {k for k in flat if flat[k] != want[k]}
    assert changed == set(method.overrides) | ({"synthesis.ground_truth"} if recomputes else set()) | \
        {"run.stages"}, (name, changed)
    fps = pipeline.fingerprints(var, specs)
    assert all(fps[s] == run_fps[s] for s in ("collect", "tokenizer")), name  # still linked from the run
