"""The policy stage's training sets, one per method of the registry (methods/), and the stage itself,
on a synthetic run directory (ray-cast plane scene: the "true" frames of a synthesised clip are
rendered exactly from its actions, the "world model" frames are those plus noise)."""

import json

import jax.numpy as jnp
import numpy as np
import pytest
from policy_cases import make_synthetic_run, tiny_config

from wmdagger_jax import methods, metrics, pipeline
from wmdagger_jax.rundir import RunDir
from wmdagger_jax.stages import policy as stage
from wmdagger_jax.training import policy as pt


@pytest.fixture(scope="module")
def stage_workdir(tmp_path_factory):
  wd = tmp_path_factory.mktemp("run")
  return (wd, *make_synthetic_run(wd))


def _ctx(wd, cfg, name="policy"):
  out = wd / f"{name}.partial"
  out.mkdir(exist_ok=True)
  return pipeline.StageContext(name, cfg, wd, out, metrics.MetricLogger(wd / "logs", tensorboard=False))


def _stage_config(methods="bc,wm_dagger"):
  cfg = tiny_config(steps=20)
  cfg.synthesis.update(continuation_steps=3, shard_size=64)
  cfg.eval.methods = methods
  return cfg


def test_training_sets_of_each_method(stage_workdir):
  wd, demos, plan, true, noisy, keep = stage_workdir
  ctx = _ctx(wd, _stage_config())
  inputs = methods.Inputs(config=ctx.config, run=RunDir(wd, reader="policy"), demos=demos, out_dir=ctx.out_dir,
                          log=ctx.log.write)

  def training_set(name):
    return methods.get(name).build(inputs)

  bc, f_bc = training_set("bc")
  assert len(bc) == 3 and f_bc == {"demos": 3, "virtual": 0}
  wm, f_wm = training_set("wm_dagger")
  assert f_wm["virtual"] == keep.sum() and all(e["source"] == "virtual" for e in wm[3:])
  nf, f_nf = training_set("wm_dagger_no_filter")
  assert f_nf["virtual"] == 6  # every clip, filter bypassed
  orc, f_orc = training_set("oracle_wm")
  assert f_orc["virtual"] == 6
  for r in range(6):  # the recovery frames Î_{k+1..2k}: world model's vs the simulator's own
    np.testing.assert_array_equal(nf[3 + r]["image"][:2], noisy[r, 2:])
    np.testing.assert_array_equal(orc[3 + r]["image"][:2], true[r, 2:])
    np.testing.assert_array_equal(orc[3 + r]["action"], nf[3 + r]["action"])
  # the kept clips are the filter's
  kept_clips = sorted(e["meta"]["clip"] for e in wm[3:])
  assert kept_clips == list(np.flatnonzero(keep))
  ok, f_ok = training_set("oracle_wm_kept")  # the diagnostic: the simulator's frames of the kept clips
  assert f_ok["virtual"] == keep.sum() and [e["meta"]["clip"] for e in ok[3:]] == list(np.flatnonzero(keep))
  for e in ok[3:]:
    np.testing.assert_array_equal(e["image"][:2], true[e["meta"]["clip"], 2:])
  cp, f_cp = training_set("copy_pivot")  # the diagnostic: every recovery frame is the real I_m
  for r in range(6):
    np.testing.assert_array_equal(cp[3 + r]["image"][:2], np.stack([demos[plan.episode[r]]["image"][plan.pivot[r]]] * 2))
  rp, f_rp = training_set("reproject_pivot")  # the diagnostic: I_m reprojected through the table to each pose
  assert f_rp["virtual"] == 6
  for r in range(6):  # the plane scene is all table: its renders but at the tiles' edges (bilinear, 32 px) and holes
    np.testing.assert_array_equal(rp[3 + r]["action"], nf[3 + r]["action"])
    got, want, copy = (x.astype(np.float64) for x in (rp[3 + r]["image"][:2], true[r, 2:], cp[3 + r]["image"][:2]))
    assert ((got - want) ** 2).mean() < 0.7 * ((copy - want) ** 2).mean()
  # filter.reproject_views: the pixels I_m did not see taken from the demo's neighbouring frames first
  inputs.config.filter.reproject_views = 5
  rp5, _ = training_set("reproject_pivot")
  inputs.config.filter.reproject_views = 1
  err = {name: sum(((eps[3 + r]["image"][:2].astype(np.float64) - true[r, 2:]) ** 2).mean() for r in range(6))
         for name, eps in (("one", rp), ("five", rp5))}
  assert err["five"] < 0.9 * err["one"]
  # the departure: I_m reprojected where the pivot camera saw the table, the world model's frame elsewhere
  rw, f_rw = training_set("wm_dagger_reproject_no_filter")
  assert f_rw["virtual"] == 6
  from_reprojection = []
  for r in range(6):
    np.testing.assert_array_equal(rw[3 + r]["action"], nf[3 + r]["action"])
    got, rep, gen = rw[3 + r]["image"][:2], rp[3 + r]["image"][:2], nf[3 + r]["image"][:2]
    assert ((got == rep).all(-1) | (got == gen).all(-1)).all()  # each pixel the reprojection's or the model's
    differ = (rep != gen).any(-1)
    from_reprojection.append((got == rep).all(-1)[differ].mean())
  assert 0.5 < np.mean(from_reprojection) < 1.0  # mostly seen table, some holes
  rk, f_rk = training_set("wm_dagger_reproject")  # the filter's clips only
  assert [e["meta"]["clip"] for e in rk[3:]] == list(np.flatnonzero(keep))
  for e in rk[3:]:
    np.testing.assert_array_equal(e["image"], rw[3 + e["meta"]["clip"]]["image"])
  with pytest.raises(ValueError, match="unknown method"):
    training_set("nope")


@pytest.mark.slow  # test_pipeline_tiny runs the stage through pipeline.run by default
def test_policy_stage_trains_each_method(stage_workdir):
  wd, demos, *_ = stage_workdir
  ctx = _ctx(wd, _stage_config("bc,wm_dagger"))
  summary = stage.run(ctx)
  assert set(summary["methods"]) == {"bc", "wm_dagger"}
  assert summary["methods"]["wm_dagger"]["virtual"] > 0 and summary["methods"]["bc"]["steps"] == 20
  assert json.loads((ctx.out_dir / "methods.json").read_text()) == json.loads(json.dumps(summary["methods"]))
  pol = pt.load_policy(ctx.out_dir / "wm_dagger")
  a = np.asarray(pol.jitted(jnp.asarray(demos[0]["image"][:2]), jnp.asarray(demos[0]["pose"][:2])))
  assert a.shape == (2, 4, 8) and np.isfinite(a).all()
  again = stage.run(ctx)  # complete methods are not retrained
  assert again["methods"]["bc"]["steps"] == 20
