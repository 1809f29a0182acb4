"""Training, saving and loading the visuomotor policy (models/policy.py): the library behind the
`policy` stage and the baselines.

    summary = train_policy(episodes, out_dir, config, seed=..., log=..., progress=...)
    policy = load_policy(out_dir)          # needs nothing but out_dir
    chunk = policy(image, pose)            # uint8 [B, H, W, 3], [B, 7] -> absolute actions [B, horizon, 8]

On disk (out_dir):
  policy.json   model hyper-parameters, action representation, normalisation statistics (copied
                from data.windows.policy_stats; also written as action_stats.json), training summary
  ckpt/         training checkpoints (training.Checkpointer; resume after an interrupt)
  params/       the EMA weights used for acting (orbax StandardCheckpointer), written last
The train step is training.steps.make_train_step (jitted once, donated, NaN-guarded), sharded over
parallel.make_mesh(): batch split on the data axis, parameters replicated.
"""

from __future__ import annotations

import json
import pathlib
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
from flax import nnx

from wmdagger_jax import parallel
from wmdagger_jax.data import loader as wm_loader
from wmdagger_jax.data import windows
from wmdagger_jax.models import policy as policy_model
from wmdagger_jax.training import checkpoint as wm_ckpt
from wmdagger_jax.training import loop as wm_loop
from wmdagger_jax.training import state as wm_state
from wmdagger_jax.training import steps as wm_steps

META_FILE = "policy.json"


def model_spec(policy_cfg, image_size, rotation_repr: str) -> dict:
  """The JSON-able arguments of PolicyNet for a config's policy section."""
  return dict(image_size=[int(s) for s in image_size], horizon=int(policy_cfg.horizon),
              action_dim=windows.action_dim(rotation_repr),
              encoder_channels=[int(c) for c in policy_cfg.encoder_channels],
              hidden_size=int(policy_cfg.hidden_size), head=str(policy_cfg.head),
              use_proprio=bool(policy_cfg.use_proprio))


def build_model(spec: dict, seed: int = 0, *, abstract: bool = False) -> policy_model.PolicyNet:
  """PolicyNet of `spec`, initialised from `seed` in one jitted program (stages.tokenizer.init_module:
  one compile instead of one per parameter shape), or with abstract=True only its structure
  (ShapeDtypeStruct leaves, nothing computed) as the target of a restore."""
  from wmdagger_jax.stages.tokenizer import init_module
  kw = dict(spec)
  kw["image_size"] = tuple(kw["image_size"])
  kw["encoder_channels"] = tuple(kw["encoder_channels"])
  ctor = lambda: policy_model.PolicyNet(**kw, rngs=nnx.Rngs(seed))
  return nnx.eval_shape(ctor) if abstract else init_module(ctor)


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
  """loss(params, batch, rng) -> (loss, metrics) for training.steps.make_train_step."""
  shift, jitter = int(policy_cfg.augment_shift), float(policy_cfg.color_jitter)

  def loss(params, batch, rng):
    model = nnx.merge(graphdef, params)
    return policy_model.loss_fn(model, batch, rng, augment_shift=shift, color_jitter=jitter)

  return loss


def train_policy(episodes: Sequence[dict], out_dir, config, *, seed: int = 0, log: Callable | None = None,
                 progress: Callable | None = None, mesh=None, extra_meta: dict | None = None) -> dict:
  """Trains one policy on `episodes` (D, or D ∪ D_virtual) into out_dir; resumes from out_dir/ckpt.

  config: the run config (reads policy.*, data.action_mode/rotation_repr, sim.image_size).
  Returns the summary (also in policy.json): steps, samples, final loss, parameter count.
  """
  pc, dc = config.policy, config.data
  out_dir = pathlib.Path(out_dir)
  out_dir.mkdir(parents=True, exist_ok=True)
  mesh = parallel.make_mesh() if mesh is None else mesh
  parallel.check_divisible(pc.batch_size, mesh, "policy.batch_size")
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
  model = build_model(spec, seed)
  graphdef, params = nnx.split(model)
  n_params = int(sum(np.prod(x.shape) for x in jax.tree.leaves(params)))
  optimizer, schedule = wm_state.make_optimizer(pc.learning_rate, pc.steps, pc.warmup_steps,
                                                pc.weight_decay, pc.grad_clip)
  repl = parallel.replicated(mesh)
  state = jax.device_put(wm_state.create_train_state(params, optimizer), repl)
  step_fn = _train_step(graphdef, spec, pc, optimizer, schedule, repl, mesh)
  it = wm_loader.BatchIterator(arrays, batch_size, seed=seed, process_index=jax.process_index(),
                               process_count=jax.process_count(), prefetch=0)
  get_batch = lambda step: parallel.shard_batch(it.batch(step), mesh)
  last = {}

  def on_log(step, values):
    last.update(values)
    if log is not None:
      log(step, values)

  ckpt = wm_ckpt.Checkpointer(out_dir / "ckpt", max_to_keep=2)  # 2: a damaged latest falls back to the other
  try:
    state = wm_loop.train_loop(state=state, train_step=step_fn, get_batch=get_batch, num_steps=pc.steps,
                               rng=jax.random.key(seed), checkpointer=ckpt, checkpoint_every=pc.checkpoint_every,
                               log=on_log, log_every=config.run.log_every, progress=progress)
  finally:
    ckpt.close()
  summary = {"steps": int(jax.device_get(state.step)), "samples": int(n),
             "episodes": len(episodes), "params": n_params, "final_loss": last.get("loss")}
  meta = {"model": spec, "action_mode": dc.action_mode, "rotation_repr": dc.rotation_repr,
          "execute_steps": int(pc.execute_steps), "flow_steps": int(pc.flow_steps),
          "stats": _jsonable(stats), "summary": summary, **(extra_meta or {})}
  save_params(out_dir / "params", jax.device_get(state.ema_params))  # every process (orbax coordinates)
  if jax.process_index() == 0:  # policy.json last: its presence marks a complete policy
    windows.save_stats(str(out_dir / windows.STATS_FILE), stats)
    tmp = out_dir / f".{META_FILE}.tmp"
    tmp.write_text(json.dumps(meta, indent=1, sort_keys=True))
    tmp.replace(out_dir / META_FILE)
  return summary


_STEP_CACHE: dict = {}


def _train_step(graphdef, spec: dict, pc, optimizer, schedule, repl, mesh):
  """The jitted train step, shared by every policy of the same architecture and optimiser settings
  (the methods of a run differ only in their data), so it is compiled once per process, not once per
  method (each compile of the tiny step costs seconds to tens of seconds of CPU)."""
  keys = ("learning_rate", "steps", "warmup_steps", "weight_decay", "grad_clip", "ema_decay", "ema_bias_correction",
          "augment_shift", "color_jitter")
  key = (graphdef, json.dumps(spec, sort_keys=True), tuple(float(pc[k]) for k in keys), mesh, repl)
  if key not in _STEP_CACHE:
    if len(_STEP_CACHE) >= 8:
      _STEP_CACHE.clear()
    _STEP_CACHE[key] = wm_steps.make_train_step(make_loss(graphdef, pc), optimizer, ema_decay=pc.ema_decay,
                                                ema_bias_correction=pc.ema_bias_correction, schedule=schedule,
                                                state_sharding=repl)
  return _STEP_CACHE[key]


def _jsonable(v):
  if isinstance(v, dict):
    return {k: _jsonable(u) for k, u in v.items()}
  return np.asarray(v).tolist() if isinstance(v, (np.ndarray, np.generic, jax.Array)) else v


def save_params(path, params) -> None:
  path = pathlib.Path(path).absolute()
  ckptr = ocp.StandardCheckpointer()
  ckptr.save(path, params, force=True)
  ckptr.wait_until_finished()


class Policy:
  """A loaded policy: `policy(image, pose, gripper=None, rng=None) -> absolute chunk [B, horizon, 8]`.

  image uint8 [B, H, W, 3] (the eye-in-hand frame), pose f32 [B, 7] (the observed end-effector pose,
  t metres + q wxyz), gripper f32 [B] (only needed with use_proprio). Pure jnp: call it inside a
  jitted rollout, or use `policy.jitted` from the host. Attributes: horizon, execute_steps,
  action_mode, rotation_repr, meta (policy.json).
  """

  def __init__(self, graphdef, params, meta: dict):
    self.graphdef, self.params, self.meta = graphdef, params, meta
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
    """Everything a method's policy differs in: {"params", "action_stats", "proprio_stats"} (a pytree)."""
    return {"params": self.params, "action_stats": self.action_stats, "proprio_stats": self.proprio_stats}

  @property
  def signature(self) -> tuple:
    """Hashable key of the static structure: policies with equal signatures share one compiled
    program that takes `variables` as an argument (`apply`), e.g. every method's policy of a run."""
    return (self.graphdef, self.horizon, self.action_mode, self.rotation_repr, self.flow_steps, self.use_proprio)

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
  model = build_model(meta["model"], abstract=True)
  graphdef, abstract = nnx.split(model)
  target = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), abstract)
  params = ocp.StandardCheckpointer().restore(directory / "params", target)
  return Policy(graphdef, params, meta)
