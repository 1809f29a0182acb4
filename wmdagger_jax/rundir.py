"""The run directory as one API: where every stage's artefacts are and how each loads.

    run = RunDir("runs/push_tiny")
    demos, plan = run.demos(), run.plan()
    policy = run.policy("wm_dagger")

DIR/<stage>/ holds a complete stage (pipeline.py: `_stage.json` marks it); a loader raises
StageError naming the stage when it is not complete (`reader`, the stage asking, is named too).
Inside a stage's directory each writer names its own files (training/tokenizer.py, world_model.py,
policy.py; aggregation/synthesis.py, virtual.py); this module is where they meet:

  collect/      demos/ (RLDS: the task demos D), play/ (RLDS: D_P), videos/, collect.json
  tokenizer/    training/tokenizer.py's layout            -> tokenizer()
  world_model/  training/world_model.py's layout          -> world_model()
  synthesize/   plan.npz, shards/, synthesis.json          -> plan(), shards(), true_frames()
  filter/       d_virtual/, filter.npz, filter.json        -> d_virtual(), filter_scores(), clips()
  policy/       <method>/ (training/policy.py's layout), methods.json, variants/<method>/ (a nested
                run directory of an ablation), dmd_generator/, dagger_rounds/   -> policy(m)
  evaluate/     results.json, methods/<m>.json, videos/<m>_<i>.mp4|gif   -> results()
  report/       report.json, report.md, plots/, videos/, figures/ (copied to DIR/report.{json,md})
"""

from __future__ import annotations

import json
import pathlib
from typing import Iterable

import numpy as np

from wmdagger_jax import config as wm_config
from wmdagger_jax import pipeline
from wmdagger_jax.aggregation import rollout, synthesis, virtual
from wmdagger_jax.aggregation.corrective import Plan
from wmdagger_jax.data import rlds
from wmdagger_jax.methods import dagger_oracle as dagger_method
from wmdagger_jax.methods import dmd as dmd_method
from wmdagger_jax.sim import env as sim_env
from wmdagger_jax.training import policy as policy_lib
from wmdagger_jax.training import tokenizer as tokenizer_lib
from wmdagger_jax.training import world_model as world_model_lib
from wmdagger_jax.workdir import StageError

DEMOS, PLAY, VIDEOS = "demos", "play", "videos"
METHODS_JSON = "methods.json"           # policy: per-method training-set facts and summaries
VARIANTS_DIR = "variants"               # policy: the nested run directory of an ablation's override
DMD_GENERATOR_DIR = dmd_method.GENERATOR_DIR        # policy: the DMD-style generator (a world model's layout)
DMD_FIDELITY_FILE = "fidelity.json"                 # ... its recovery frames against the simulator
DAGGER_ROUNDS_DIR = dagger_method.ROUNDS_DIR        # policy: DAgger's intermediate policies, round_<r>/
RESULTS_JSON = "results.json"           # evaluate: every method's success flags and lengths
EVAL_METHODS_DIR = "methods"            # evaluate: methods/<m>.json as each method finishes


def load_episodes(d: pathlib.Path, what: str) -> list[dict]:
  """The RLDS episodes in `d`; FileNotFoundError naming `what` writes them when there is no `d`."""
  if not d.exists():
    raise FileNotFoundError(f"{d} does not exist: {what} writes it")
  return rlds.read_episodes(str(d))


class RunDir:
  """The artefacts of the run directory `root` (module docstring). Loaded models are cached."""

  def __init__(self, root, *, reader: str | None = None, allowed: Iterable[str] | None = None):
    """reader: who reads (named in errors); allowed: the only stages it may read (None: any), e.g. a
    method's declared `Method.reads`."""
    self.root = pathlib.Path(root)
    self.reader = reader
    self.allowed = None if allowed is None else tuple(allowed)
    self._cache: dict = {}

  def __repr__(self) -> str:
    return f"RunDir({str(self.root)!r})"

  # -------------------------------------------------------------------------------- stages
  def stage_dir(self, stage: str) -> pathlib.Path:
    """DIR/<stage>, complete; StageError otherwise, or when `stage` is not one this reader may read."""
    if self.allowed is not None and stage not in self.allowed:
      raise StageError(f"{self.reader or 'this reader'} declares that it reads only {self.allowed}, but asked for "
                       f"the outputs of {stage!r}: add {stage!r} to its reads (its reuse key must cover them)")
    d = self.root / stage
    if not (d / pipeline.MARKER).exists():
      who = f"stage {self.reader!r} needs" if self.reader else "this needs"
      raise StageError(f"{who} the outputs of {stage!r}, which is not complete in {self.root}")
    return d

  def summary(self, stage: str) -> dict | None:
    """The summary in stage's `_stage.json`; None when the stage is not complete."""
    status = pipeline.stage_status(self.root, stage)
    return None if status is None else status.get("summary", {})

  # -------------------------------------------------------------------------------- collect
  def demos(self) -> list[dict]:
    """The task demonstrations D (collect/demos), every episode, in memory."""
    eps = load_episodes(self.stage_dir("collect") / DEMOS, "the collect stage (the task demos)")
    if not eps:
      raise ValueError(f"{self.root / 'collect' / DEMOS} holds no episodes")
    return eps

  def training_episodes(self, *, include_play: bool = True) -> list[dict]:
    """collect/demos and, if include_play, collect/play: what the tokenizer and world model train on."""
    collect = self.stage_dir("collect")
    eps = load_episodes(collect / DEMOS, "the collect stage (the task demos)")
    if include_play and (collect / PLAY).exists():
      eps += rlds.read_episodes(str(collect / PLAY))
    if not eps:
      raise ValueError(f"no episodes found in {collect} ({DEMOS}{', ' + PLAY if include_play else ''})")
    return eps

  def expert_demos(self) -> list[dict]:
    """The demos whose source is "expert": the episodes a synthesis plans its pivots over (a Plan's
    `episode` indexes this list)."""
    eps = [e for e in self.training_episodes(include_play=False) if e["source"] == "expert"]
    if not eps:
      raise ValueError(f"no expert episodes in {self.root / 'collect' / DEMOS}: nothing to synthesise from")
    return eps

  # -------------------------------------------------------------------------------- models
  def tokenizer(self):
    """(VAE with the EMA weights, LatentStats) of the tokenizer stage."""
    return tokenizer_lib.load_tokenizer(self.stage_dir("tokenizer"))

  def world_model(self):
    """(WorldModel, params {"tokenizer", "dit"}, Camera, hand_eye [4, 4]) of the world_model stage."""
    if "world_model" not in self._cache:
      self._cache["world_model"] = world_model_lib.load_world_model(self.stage_dir("world_model"),
                                                                   self.stage_dir("tokenizer"))
    return self._cache["world_model"]

  # -------------------------------------------------------------------------------- synthesize
  def plan(self) -> Plan:
    """The synthesis' Plan (synthesize/plan.npz; plans of older runs load too)."""
    return Plan.load(self.stage_dir("synthesize") / synthesis.PLAN_FILE)

  def shards(self, shard_size: int) -> dict[str, np.ndarray]:
    """Every clip's frames: {"rows" [N], "frames" uint8 [N, 2k, H, W, 3], "true_frames" (same, when
    the simulator replayed them)}; shard_size: the config's synthesis.shard_size."""
    key = ("shards", shard_size)
    if key not in self._cache:
      self._cache[key] = synthesis.read_shards(self.stage_dir("synthesize"), len(self.plan()), shard_size)
    return self._cache[key]

  def true_frames(self, config, demos) -> np.ndarray:
    """uint8 [N, 2k, H, W, 3]: the simulator's frame after each synthesised action (the shards'
    true_frames, or rendered now by replaying the simulator from the demos' sim_state)."""
    shards = self.shards(config.synthesis.shard_size)
    if "true_frames" in shards:
      return shards["true_frames"]
    if not rollout.has_sim_state(demos):
      raise ValueError("the simulator's frames need demos with sim_state (simulated demos) to replay")
    plan = self.plan()
    replay = rollout.make_replay(sim_env.make_env(config.sim, render=True), min(config.synthesis.batch_size, len(plan)))
    return replay(rollout.sim_states_at(demos, plan.episode, plan.pivot), plan.actions)

  # -------------------------------------------------------------------------------- filter
  def filter_scores(self) -> tuple[np.ndarray, np.ndarray, str]:
    """(similarity [N], keep [N] bool, the encoder's name) of the filter stage."""
    d = self.stage_dir("filter")
    with np.load(d / virtual.SCORES_FILE) as z:
      sim, keep = z["similarity"], z["keep"]
    return sim, keep, json.loads((d / pipeline.MARKER).read_text()).get("summary", {}).get("encoder", "?")

  def d_virtual(self) -> list[dict]:
    """D_virtual (filter/d_virtual); [] when the filter kept no clip."""
    d = self.stage_dir("filter")
    path = d / virtual.D_VIRTUAL_DIR
    if not path.exists():
      if not (d / virtual.SCORES_FILE).exists():
        raise FileNotFoundError(f"{d} holds neither {virtual.D_VIRTUAL_DIR}/ nor {virtual.SCORES_FILE}: is it a "
                                f"filter stage?")
      return []
    eps = rlds.read_episodes(str(path))
    bad = [i for i, ep in enumerate(eps) if ep["source"] != "virtual"]
    if bad:
      raise ValueError(f"{path}: episode {bad[0]} has source={eps[bad[0]]['source']!r}, expected 'virtual'")
    return eps

  def clips(self, config, demos, frames: np.ndarray | None = None, kept_only: bool = False) -> list[dict]:
    """The recovery phase of EVERY synthesised clip (no filtering; kept_only: only those the filter
    kept) as virtual episodes, with the world model's frames or `frames` [N, 2k, H, W, 3] given for
    the same plan (the simulator's, ...), the recovery poses' frames taken as synthesis.recovery_frames
    says; each carries the filter's similarity and encoder name in its meta."""
    plan = self.plan()
    if frames is None:
      frames = self.shards(config.synthesis.shard_size)["frames"]
    sim, keep, encoder = self.filter_scores()
    return virtual.virtual_episodes(demos, plan, frames, np.flatnonzero(keep) if kept_only else None,
                                    continuation=config.synthesis.continuation_steps, similarity=sim, encoder=encoder,
                                    recovery=virtual.recovery_source(config))

  # -------------------------------------------------------------------------------- policy, evaluate
  def policy_dir(self, method: str) -> pathlib.Path:
    return self.stage_dir("policy") / method

  def policy(self, method: str) -> policy_lib.Policy:
    """The trained policy of `method` (policy/<method>/)."""
    return policy_lib.load_policy(self.policy_dir(method))

  def policy_facts(self) -> dict:
    """policy/methods.json: per method its training-set facts and training summary ({} if absent)."""
    path = self.root / "policy" / METHODS_JSON
    return json.loads(path.read_text()) if path.exists() else {}

  def dmd_fidelity(self) -> dict | None:
    """The DMD-style generator's recovery-frame fidelity against the simulator, if it was measured."""
    path = self.root / "policy" / DMD_GENERATOR_DIR / DMD_FIDELITY_FILE
    return json.loads(path.read_text()) if path.exists() else None

  def results(self) -> dict:
    """evaluate/results.json: {"num_episodes", "seed", "methods": {m: {"success", "length"}}}."""
    path = self.root / "evaluate" / RESULTS_JSON
    if not path.exists():
      raise FileNotFoundError(f"{path} does not exist: run the evaluate stage first")
    return json.loads(path.read_text())


def link_matching_stages(config, sources: Iterable[pathlib.Path], dest: pathlib.Path,
                         stages: Iterable[str] = wm_config.STAGES, specs=None) -> list[str]:
  """Links into `dest` every completed stage dir of `sources` whose fingerprint equals the one
  `config` gives it (so `pipeline.run` skips it); returns the linked stage names. Never replaces anything in
  dest. Sweeps share stages between cells this way, and the policy stage a method's nested run with
  the main run. specs: the stage registry (default pipeline.registered_stages())."""
  dest.mkdir(parents=True, exist_ok=True)
  fps = pipeline.fingerprints(config, pipeline.registered_stages() if specs is None else specs)
  linked = []
  for stage_name in stages:
    link = dest / stage_name
    if link.exists() or link.is_symlink() or stage_name not in fps:
      continue
    for src in sources:
      status = pipeline.stage_status(src, stage_name)
      if status is not None and status["fingerprint"] == fps[stage_name]:
        link.symlink_to((pathlib.Path(src) / stage_name).resolve(), target_is_directory=True)
        linked.append(stage_name)
        break
  return linked
