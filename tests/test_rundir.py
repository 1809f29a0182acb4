"""The run directory's API (rundir.py) on a synthetic run: every artefact loads by name, a stage that
is not complete is refused naming it and the stage asking, stages of another run directory with the
same fingerprint are linked."""

import json

import numpy as np
import pytest
from policy_cases import make_synthetic_run
from test_pipeline import load_config, make_specs

from wmdagger_jax import pipeline, rundir
from wmdagger_jax.aggregation.corrective import Plan
from wmdagger_jax.rundir import RunDir
from wmdagger_jax.workdir import StageError


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
  wd = tmp_path_factory.mktemp("run")
  return wd, make_synthetic_run(wd)


def test_every_artefact_loads_by_name(synthetic):
  wd, (demos, plan, true, noisy, keep) = synthetic
  run = RunDir(wd)
  assert len(run.demos()) == len(run.expert_demos()) == 3
  got = run.plan()
  assert isinstance(got, Plan) and np.array_equal(got.actions, plan.actions)
  np.testing.assert_array_equal(run.shards(64)["frames"], noisy)
  np.testing.assert_array_equal(run.true_frames(load_config(), demos), true)
  sim, kept, encoder = run.filter_scores()
  np.testing.assert_array_equal(kept, keep)
  assert encoder == "pixels" and sim.shape == (6,)
  assert [e["meta"]["clip"] for e in run.d_virtual()] == list(np.flatnonzero(keep))
  cfg = load_config()
  cfg.synthesis.update(continuation_steps=3, shard_size=64)
  clips = run.clips(cfg, demos)
  assert len(clips) == 6 and all(c["meta"]["encoder"] == "pixels" for c in clips)
  np.testing.assert_array_equal(clips[2]["image"][:2], noisy[2, 2:])  # the world model's recovery frames
  assert run.policy_facts() == {} and run.dmd_fidelity() is None


def test_an_incomplete_stage_is_refused_naming_it(tmp_path):
  with pytest.raises(StageError, match=r"stage 'policy' needs the outputs of 'collect', which is not complete"):
    RunDir(tmp_path, reader="policy").demos()
  with pytest.raises(FileNotFoundError, match="run the evaluate stage first"):
    RunDir(tmp_path).results()


def test_a_reader_limited_to_some_stages_is_refused_the_others(synthetic):
  wd, (demos, *_rest) = synthetic
  run = RunDir(wd, reader="method 'bc'", allowed=("collect",))
  assert len(run.demos()) == len(demos)  # collect: allowed
  with pytest.raises(StageError, match=r"method 'bc' declares that it reads only \('collect',\), but asked for "
                                       r"the outputs of 'filter'"):
    run.d_virtual()
  with pytest.raises(StageError, match="'synthesize'"):
    run.plan()


def test_stages_of_another_run_with_the_same_fingerprint_are_linked(tmp_path):
  cfg, specs = load_config(), make_specs(type("Calls", (), {"log": []})())
  pipeline.run(cfg, tmp_path / "a", specs=specs, echo=lambda m: None)
  other = cfg.copy_and_resolve_references()
  other.tokenizer.steps += 1  # the tokenizer differs, collect does not
  linked = rundir.link_matching_stages(other, [tmp_path / "a"], tmp_path / "b", specs=specs)
  assert linked == ["collect"] and (tmp_path / "b" / "collect").is_symlink()
  assert json.loads((tmp_path / "b" / "collect" / pipeline.MARKER).read_text())["stage"] == "collect"
