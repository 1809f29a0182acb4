"""The config (config/): every key declared once (default, tiny value, rule), the tasks' own values
applied by base_config(task, variant), one variant parser, keys nothing reads dropped."""

import ast
import pathlib

import pytest

from wmdagger_jax import config as wm_config
from wmdagger_jax import configs as wm_configs
from wmdagger_jax.config import keys
from wmdagger_jax.sim import tasks as sim_tasks

ROOT = pathlib.Path(__file__).resolve().parents[2]


def test_every_declared_key_is_in_the_config_once_and_its_values_pass_its_rule():
  for task in sim_tasks.TASKS:
    for variant in keys.VARIANTS:
      c = wm_config.base_config(task, variant)
      flat = wm_config.flatten(c)
      assert set(flat) == set(keys.declared()), (task, variant)
      for name, key in keys.declared().items():
        ok, expected = key.rule(flat[name])
        assert ok, f"{task}:{variant} {name}={flat[name]!r}: expected {expected}"
      wm_config.validate_config(c)


def test_the_task_applies_its_own_values_after_the_variant():
  for task, info in sim_tasks.TASKS.items():
    for variant in keys.VARIANTS:
      c = wm_config.base_config(task, variant)
      assert (c.name, c.sim.task, c.variant) == (task, task, variant)
      for key, value in info.config[variant].items():
        sec, name = key.split(".")
        assert c[sec][name] == value, (task, variant, key)
  assert wm_config.base_config("pick_place", "tiny").sim.max_episode_steps == 110
  assert wm_config.base_config("insert").sim.max_episode_steps == 150
  with pytest.raises(ValueError, match="unknown task 'stack'"):
    wm_config.base_config("stack")


def test_the_packaged_task_configs_are_their_tasks_base_config():
  for task in sim_tasks.TASKS:
    for variant in keys.VARIANTS:
      assert wm_configs.load(f"{task}:{variant}").to_dict() == wm_config.base_config(task, variant).to_dict()


def test_one_variant_parser():
  assert [wm_config.parse_variant(a) for a in (None, "", "gpu", " tiny ")] == ["gpu", "gpu", "gpu", "tiny"]
  with pytest.raises(ValueError, match="unknown config variant 'huge'; expected 'tiny' or 'gpu'"):
    wm_config.parse_variant("huge")
  for spec in ("push", "sweeps/push_ablations"):
    with pytest.raises(wm_configs.ConfigFileError, match="unknown config variant 'huge'"):
      wm_configs.load(f"{spec}:huge")
  for spec in wm_configs.SWEEPS:
    with pytest.raises(wm_configs.ConfigFileError, match="unknown config variant 'huge'"):
      wm_configs.load(f"{spec}:huge", sweep=True)


def test_the_config_is_locked_against_new_keys():
  c = wm_config.base_config()
  c.policy.steps = 7  # values change
  with pytest.raises(AttributeError):
    c.policy.stepz = 7


def test_data_prefetch_is_gone_and_every_key_is_read_somewhere():
  """A key nothing reads would re-run every stage whose section holds it when changed: each declared
  key's name appears as an attribute or item read in the package outside config/."""
  assert "data.prefetch" not in keys.declared()
  read = set()
  for path in (ROOT / "wmdagger_jax").rglob("*.py"):
    if path.parent.name == "config":
      continue
    for node in ast.walk(ast.parse(path.read_text())):
      if isinstance(node, ast.Attribute):
        read.add(node.attr)
      elif isinstance(node, ast.Constant) and isinstance(node.value, str):
        read.add(node.value)
  unread = [name for name, key in keys.declared().items() if key.name not in read]
  assert not unread, unread


def test_eval_objects_is_pick_places_evaluation_object_set():
  """eval.objects: 'same' follows sim.objects; another set applies to pick_place only (a clear error on
  another task, before any work); the task built for the evaluation holds that set's objects."""
  from wmdagger_jax.sim import env as sim_env
  from wmdagger_jax.sim.tasks import pick_place
  c = wm_configs.load("pick_place:tiny")
  assert wm_config.eval_objects(c) == "seen"
  c.eval.objects = "unseen"
  wm_config.validate_config(c)
  assert wm_config.eval_objects(c) == "unseen"
  task = sim_env.make_task(c.sim, objects=wm_config.eval_objects(c))
  assert sorted(task.objects.tolist()) == sorted(pick_place.UNSEEN)
  assert sorted(sim_env.make_task(c.sim).objects.tolist()) == sorted(pick_place.SEEN)  # collect's: the demos'
  p = wm_configs.load("push:tiny")
  assert wm_config.eval_objects(p) is None
  p.eval.objects = "unseen"
  with pytest.raises(wm_config.ConfigError, match="eval.objects other than 'same' needs sim.task='pick_place'"):
    wm_config.validate_config(p)


def test_the_two_round_trip_options_exclude_each_other():
  c = wm_configs.load("push:tiny")
  c.policy.roundtrip_augment = True
  wm_config.validate_config(c)
  c.policy.image_roundtrip = True
  with pytest.raises(wm_config.ConfigError, match="policy.roundtrip_augment and policy.image_roundtrip exclude"):
    wm_config.validate_config(c)


def test_synthesis_guidance_defaults_to_the_world_models_and_needs_a_null_condition():
  """synthesis.guidance: 0 takes world_model.guidance, any other value is the clips' own; a value other
  than 1 without cond_dropout (no unconditional model to guide from) is refused before any work,
  naming the key, and a config saved before the key existed resolves to world_model.guidance."""
  c = wm_configs.load("push:tiny")
  assert c.synthesis.guidance == 0.0 and wm_config.synthesis_guidance(c) == 1.0
  c.synthesis.guidance = 2.5
  with pytest.raises(wm_config.ConfigError, match=r"synthesis\.guidance != 1 needs world_model\.cond_dropout > 0"):
    wm_config.validate_config(c)
  c.world_model.cond_dropout = 0.1
  wm_config.validate_config(c)
  assert wm_config.synthesis_guidance(c) == 2.5
  c.synthesis.guidance = 0.0
  c.world_model.guidance = 1.5
  wm_config.validate_config(c)
  assert wm_config.synthesis_guidance(c) == 1.5
  old = c.copy_and_resolve_references()
  old.unlock()
  del old.synthesis["guidance"]
  assert wm_config.synthesis_guidance(old) == 1.5
