"""Training, saving and loading the visuomotor policy (models/policy.py): the library behind the
`policy` stage and the baselines.

    summary = train_policy(episodes, out_dir, config, seed=..., log=..., progress=...)
    policy = load_policy(out_dir)          # needs nothing but out_dir
    chunk = policy(image, pose)            # uint8 [B, H, W, 3], [B, 7] -> absolute actions [B, horizon, 8]

On disk (out_dir):
  policy.json   model hyper-parameters, action representation, normalisation statistics (copied
                from data.windows.policy_stats; also written as action_stats.json), training summary;
                written last, its presence marks a complete policy
  ckpt/         training checkpoints (training.Checkpointer; resume after an interrupt)
  params/       the EMA weights used for acting (training/params.py)
  tokenizer/    with policy.image_roundtrip: a copy of the tokenizer (tokenizer.json + params/) whose round
                trip every image goes through, in training and when acting
Training is training/trainer.py's fit: one compiled step for every policy of the same architecture
and optimiser settings (the methods of a run differ only in their data).
"""

from __future__ import annotations

import json
import pathlib
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from wmdagger_jax import workdir
from wmdagger_jax.data import windows
from wmdagger_jax.models import policy as policy_model
from wmdagger_jax.models import tokenizer as tokenizer_model
from wmdagger_jax.training import params as params_lib
from wmdagger_jax.training import tokenizer as tokenizer_lib
from wmdagger_jax.training import trainer

META_FILE = "policy.json"
TOKENIZER_DIR = "tokenizer"  # policy.image_roundtrip: the tokenizer saved with the policy


def model_spec(policy_cfg, image_size, rotation_repr: str) -> policy_model.PolicySpec:
  """The PolicyNet hyper-parameters of a config's policy section for images (H, W) pixels."""
  return policy_model.PolicySpec(image_size=tuple(int(s) for s in image_size), horizon=int(policy_cfg.horizon),
                                 action_dim=windows.action_dim(rotation_repr),
                                 encoder_channels=tuple(int(c) for c in policy_cfg.encoder_channels),
                                 hidden_size=int(policy_cfg.hidden_size), head=str(policy_cfg.head),
                                 use_proprio=bool(policy_cfg.use_proprio))


def build_model(spec: policy_model.PolicySpec, seed: int = 0, *, abstract: bool = False) -> policy_model.PolicyNet:
  """PolicyNet of `spec`, initialised from `seed` in one jitted program (training/params.py
  init_module: one compile instead of one per parameter shape), or with abstract=True only its
  structure (ShapeDtypeStruct leaves, nothing computed) as the target of a restore."""
  ctor = lambda: policy_model.PolicyNet(**spec.kwargs(), rngs=nnx.Rngs(seed))  # noqa: E731
  return params_lib.abstract_module(ctor) if abstract else params_lib.init_module(ctor)


def make_samples(episodes: Sequence[dict], horizon: int, action_mode: str, rotation_repr: str) -> dict:
  """policy_samples of every episode + their normalisation statistics: (arrays for the loader, stats)."""
  if not episodes:
    raise ValueError("no training episodes: the policy needs at least one demonstration")
  s = windows.policy_samples(episodes, horizon, action_mode=action_mode, rotation_repr=rotation_repr,
                             lazy_images=True)
  stats = windows.policy_stats(s, action_mode=action_mode, rotation_repr=rotation_repr)
  arrays = {"image": s["images"],
            "actions": windows.normalize(s["actions"], stats["action"]).astype(np.float32),
            "action_pad_mask": s["action_pad_mask"].astype(np.float32),
            "proprio": windows.normalize(s["proprio"], stats["proprio"]).astype(np.float32)}
  return arrays, stats


def make_loss(graphdef, policy_cfg) -> Callable:
  """loss(params, batch, rng) -> (loss, metrics) of the policy section's augmentation, for
  trainer.fit (the batch: models/policy.loss_fn's)."""
  shift, jitter = int(policy_cfg.augment_shift), float(policy_cfg.color_jitter)

  def loss(params, batch, rng):
    model = nnx.merge(graphdef, params)
    return policy_model.loss_fn(model, batch, rng, augment_shift=shift, color_jitter=jitter)

  return loss


def is_synthesised(episode: dict) -> bool:
  """Whether an episode is a D_virtual clip (aggregation/virtual.py marks each with meta["clip"]), as
  opposed to one whose images came from the camera (a demo, a DAgger episode)."""
  return "clip" in (episode.get("meta") or {})


def round_trip_episodes(episodes: Sequence[dict], vae) -> list[dict]:
  """The episodes with every image replaced by the round trip of the tokenizer `vae` (training/tokenizer.py
  round_trip_frames: the same models/tokenizer.round_trip the loaded policy applies when acting)."""
  lengths = [len(ep["image"]) for ep in episodes]
  frames = tokenizer_lib.round_trip_frames(vae, np.concatenate([np.asarray(ep["image"]) for ep in episodes]))
  parts = np.split(frames, np.cumsum(lengths)[:-1])  # one pass over every frame: one compiled batch shape
  return [{**ep, "image": img} for ep, img in zip(episodes, parts)]


def _save_tokenizer(vae, tokenizer_dir, out_dir: pathlib.Path) -> None:
  """Saves the tokenizer `vae` loaded from tokenizer_dir (its EMA params/, and tokenizer.json copied)
  into out_dir/tokenizer/, so that load_policy needs nothing but out_dir."""
  src = pathlib.Path(tokenizer_dir)
  dst = out_dir / TOKENIZER_DIR
  if vae.trainable:  # a "pixels" tokenizer has no parameters: its tokenizer.json says so
    params_lib.save_params(dst / "params", nnx.state(vae, nnx.Param))
  if jax.process_index() == 0:
    workdir.write_json(dst / tokenizer_lib.META_FILE, json.loads((src / tokenizer_lib.META_FILE).read_text()))


def train_policy(episodes: Sequence[dict], out_dir, config, *, seed: int = 0, log: Callable | None = None,
                 progress: Callable | None = None, mesh=None, extra_meta: dict | None = None,
                 tokenizer_dir=None) -> dict:
  """Trains one policy on `episodes` (D, or D ∪ D_virtual) into out_dir; resumes from out_dir/ckpt.

  config: the run config (reads policy.*, data.action_mode/rotation_repr, sim.image_size).
  log(step, values): the logged metrics. tokenizer_dir: a trained tokenizer's directory, needed (and
  read) only with policy.image_roundtrip: every training image goes through its round trip, and it is
  saved with the policy, which applies the same round trip when acting. With policy.roundtrip_augment
  (read from tokenizer_dir too) every episode that is no D_virtual clip (`is_synthesised`) is added once
  more through that round trip, and the policy acts on the raw frames. Returns the summary (also in
  policy.json): steps, samples, episodes, parameter count, final loss.
  """
  pc, dc = config.policy, config.data
  roundtrip = bool(pc.get("image_roundtrip", False))
  augment = bool(pc.get("roundtrip_augment", False))
  for name, on in (("image_roundtrip", roundtrip), ("roundtrip_augment", augment)):
    if on and tokenizer_dir is None:
      raise ValueError(f"policy.{name}=True: train_policy needs tokenizer_dir (a trained tokenizer's "
                       "directory, e.g. <workdir>/tokenizer), whose round trip the images go through")
  out_dir = pathlib.Path(out_dir)
  out_dir.mkdir(parents=True, exist_ok=True)
  if roundtrip or augment:
    vae, _ = tokenizer_lib.load_tokenizer(tokenizer_dir)  # read once: round trip and copy alike
  if roundtrip:
    episodes = round_trip_episodes(episodes, vae)
  if augment:
    real = [ep for ep in episodes if not is_synthesised(ep)]
    episodes = [*episodes, *round_trip_episodes(real, vae)] if real else list(episodes)
  image_size = tuple(np.shape(episodes[0]["image"])[1:3]) if episodes else tuple(config.sim.image_size)
  arrays, stats = make_samples(episodes, pc.horizon, dc.action_mode, dc.rotation_repr)
  n = len(arrays["actions"])
  batch_size = int(pc.batch_size)
  if n < batch_size:  # few-shot: sample with replacement by repeating the index set
    reps = -(-batch_size // n)
    idx = np.tile(np.arange(n), reps)
    arrays = {k: (v[idx] if not isinstance(v, windows.LazyGather) else windows.LazyGather(v.flat, v.grid[idx]))
              for k, v in arrays.items()}
  spec = model_spec(pc, image_size, dc.rotation_repr)
  shift, jitter = int(pc.augment_shift), float(pc.color_jitter)

  result = trainer.fit(build_model(spec, seed), lambda graphdef: make_loss(graphdef, pc), trainer.host_batches(arrays, batch_size, seed=seed),
                       trainer.FitConfig.from_section(pc, "policy"), rng=jax.random.key(seed),
                       checkpoint_dir=out_dir / "ckpt", params_dir=out_dir / "params",
                       step_key=(json.dumps(spec.to_dict(), sort_keys=True), shift, jitter), log=log,
                       log_every=config.run.log_every, progress=progress, mesh=mesh)
  summary = {"steps": int(jax.device_get(result.state.step)), "samples": int(n),
             "episodes": len(episodes), "params": result.num_params, "final_loss": result.last_metrics.get("loss")}
  meta = {"model": spec.to_dict(), "action_mode": dc.action_mode, "rotation_repr": dc.rotation_repr,
          "execute_steps": int(pc.execute_steps), "flow_steps": int(pc.flow_steps),
          "image_roundtrip": roundtrip, **({"roundtrip_augment": True} if augment else {}),
          "stats": _jsonable(stats), "summary": summary, **(extra_meta or {})}
  if roundtrip:
    _save_tokenizer(vae, tokenizer_dir, out_dir)
  if jax.process_index() == 0:  # policy.json last: its presence marks a complete policy
    windows.save_stats(str(out_dir / windows.STATS_FILE), stats)
    workdir.write_json(out_dir / META_FILE, meta, indent=1)
  return summary


def _jsonable(v):
  if isinstance(v, dict):
    return {k: _jsonable(u) for k, u in v.items()}
  return np.asarray(v).tolist() if isinstance(v, (np.ndarray, np.generic, jax.Array)) else v


class Policy:
  """A loaded policy: `policy(image, pose, gripper=None, rng=None) -> absolute chunk [B, horizon, 8]`.

  image uint8 [B, H, W, 3] (the eye-in-hand frame), pose f32 [B, 7] (the observed end-effector pose,
  t metres + q wxyz), gripper f32 [B] (only needed with use_proprio). Pure jnp: call it inside a
  jitted rollout, or use `policy.jitted` from the host. Attributes: horizon, execute_steps,
  action_mode, rotation_repr, meta (policy.json). tokenizer: (graphdef, params) of the VAE whose round
  trip each image goes through first (a policy trained with policy.image_roundtrip), or None.
  """

  def __init__(self, graphdef, params, meta: dict, tokenizer=None):
    self.graphdef, self.params, self.meta = graphdef, params, meta
    self.tokenizer_graphdef, self.tokenizer_params = tokenizer if tokenizer is not None else (None, None)
    self.horizon = int(meta["model"]["horizon"])
    self.execute_steps = int(meta["execute_steps"])
    self.action_mode, self.rotation_repr = meta["action_mode"], meta["rotation_repr"]
    self.flow_steps = int(meta["flow_steps"])
    st = meta["stats"]
    self.action_stats = {k: np.asarray(st["action"][k], np.float32) for k in ("mean", "std")}
    self.proprio_stats = {k: np.asarray(st["proprio"][k], np.float32) for k in ("mean", "std")}
    self.use_proprio = bool(meta["model"]["use_proprio"])
    self.jitted = jax.jit(self.__call__)

  @property
  def variables(self) -> dict:
    """Everything a method's policy differs in: {"params", "action_stats", "proprio_stats"} (a pytree),
    and "tokenizer" (the round trip's VAE parameters) for a policy trained with policy.image_roundtrip."""
    v = {"params": self.params, "action_stats": self.action_stats, "proprio_stats": self.proprio_stats}
    if self.tokenizer_graphdef is not None:
      v["tokenizer"] = self.tokenizer_params
    return v

  @property
  def signature(self) -> tuple:
    """Hashable key of the static structure: policies with equal signatures share one compiled
    program that takes `variables` as an argument (`apply`), e.g. every method's policy of a run."""
    return (self.graphdef, self.horizon, self.action_mode, self.rotation_repr, self.flow_steps, self.use_proprio,
            self.tokenizer_graphdef)

  def normalized_chunk(self, image, pose, gripper=None, rng=None, variables=None):
    """The network's normalised chunk [B, horizon, D]."""
    v = self.variables if variables is None else variables
    model = nnx.merge(self.graphdef, v["params"])
    proprio = None
    if self.use_proprio:
      if gripper is None:
        raise ValueError("this policy uses proprioception: pass gripper [B]")
      R = windows.geometry.quat_to_matrix(pose[:, 3:7])
      raw = jnp.concatenate([pose[:, :3], windows.encode_rotation(R, self.rotation_repr),
                             jnp.asarray(gripper, jnp.float32)[:, None]], -1)
      proprio = windows.normalize(raw, {k: jnp.asarray(x) for k, x in v["proprio_stats"].items()})
    return policy_model.predict(model, image, proprio, rng, self.flow_steps)

  def apply(self, variables, image, pose, gripper=None, rng=None):
    """`__call__` with the weights and statistics given as `variables` (traced inside a jitted rollout,
    so one compilation serves every policy of the same `signature`)."""
    image = jnp.asarray(image)
    if image.dtype != jnp.uint8 or image.ndim != 4 or image.shape[-1] != 3:
      raise ValueError(f"policy expects uint8 images [B, H, W, 3], got {image.dtype} {tuple(image.shape)}")
    pose = jnp.asarray(pose, jnp.float32)
    if self.tokenizer_graphdef is not None:  # the round trip the training images went through
      image = tokenizer_model.round_trip(nnx.merge(self.tokenizer_graphdef, variables["tokenizer"]), image)
    chunk = self.normalized_chunk(image, pose, gripper, rng, variables)
    chunk = windows.unnormalize(chunk, {k: jnp.asarray(x) for k, x in variables["action_stats"].items()})
    return windows.chunk_to_absolute(pose, chunk, self.action_mode, self.rotation_repr)

  def __call__(self, image, pose, gripper=None, rng=None):
    return self.apply(self.variables, image, pose, gripper, rng)


def load_policy(directory) -> Policy:
  """The policy saved by train_policy in `directory` (policy.json + params/); nothing else needed."""
  directory = pathlib.Path(directory).absolute()
  meta_path = directory / META_FILE
  if not meta_path.exists() or not (directory / "params").exists():
    raise FileNotFoundError(f"{directory} holds no trained policy (expected {META_FILE} and params/)")
  meta = json.loads(meta_path.read_text())
  graphdef, abstract = nnx.split(build_model(policy_model.PolicySpec.from_dict(meta["model"]), abstract=True))
  tokenizer = None
  if meta.get("image_roundtrip", False):
    tokenizer = nnx.split(tokenizer_lib.load_tokenizer(directory / TOKENIZER_DIR)[0])
  return Policy(graphdef, params_lib.load_params(directory / "params", abstract), meta, tokenizer)
