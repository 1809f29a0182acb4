"""Every config key, declared once: its default (the gpu-sized one), its value in the tiny variant, and
its validation rule. A default given as a function takes the task's name (the run name, the task, the
methods a task supports); a task's own values (its episode length, ...) are the task's
(`sim.tasks.TaskInfo.config`) and are applied after these by `config.base_config(task, variant)`.

The gpu sizes are set so that the main comparison (eval.methods=bc,wm_dagger on push) runs end to
end in under ten minutes on one GPU; the tiny ones so that the whole pipeline runs on two CPU cores
in about ten minutes (BENCHMARKS.md has the stage times that set both).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

from wmdagger_jax import methods
from wmdagger_jax.config import rules as r
from wmdagger_jax.sim import tasks as sim_tasks

STAGES = ("collect", "tokenizer", "world_model", "synthesize", "filter", "policy", "evaluate", "report")
TASKS = tuple(sim_tasks.TASKS)
VARIANTS = ("tiny", "gpu")
_SAME = object()


@dataclasses.dataclass(frozen=True)
class Key:
  """One config key: name within its section, default (or default(task)), rule(value) -> (ok,
  expected), the tiny variant's value (when it differs), what it means, and `inert`: for a key added
  after runs existed, its value that means "as before the key": at that value the key is left out of
  the stages' fingerprints (pipeline.py), so adding it leaves every earlier run's stages complete."""

  name: str
  default: Any
  rule: Callable[[Any], tuple[bool, str]]
  doc: str = ""
  tiny: Any = _SAME
  inert: Any = _SAME

  def value(self, task: str, variant: str):
    if variant == "tiny" and self.tiny is not _SAME:
      return self.tiny
    return self.default(task) if callable(self.default) else self.default


def K(name, default, rule, doc="", *, tiny=_SAME, inert=_SAME) -> Key:
  return Key(name, default, rule, doc, tiny, inert)


# Section "" holds the top-level keys. Order = the order of config.json.
SECTIONS: dict[str, tuple[Key, ...]] = {
    "": (
        K("name", lambda task: task, r.run_name, "names the default workdir runs/<name>_<variant>"),
        K("variant", "gpu", r.one_of(*VARIANTS), "tiny (2 CPU cores, CI) or gpu (one H100 / H200)", tiny="tiny"),
        K("seed", 0, r.nonneg_int),
    ),
    "sim": (
        K("task", lambda task: task, r.one_of(*TASKS), "the MJX task (sim/tasks/)"),
        K("image_size", (64, 64), r.image_size, "(H, W) of the eye-in-hand camera, pixels"),
        K("fovy_deg", 75.0, r.in_range(10.0, 170.0), "vertical field of view of the pinhole camera, degrees"),
        K("control_dt", 0.05, r.positive, "seconds per control step (the policy/action rate)"),
        K("substeps", 10, r.positive_int, "physics substeps per control step (lax.scan)"),
        K("max_episode_steps", 120, r.positive_int, "control steps before an episode times out (the task's)"),
        K("num_envs", 256, r.positive_int, "environments stepped together when collecting", tiny=32),
        K("demo_noise", 0.01, r.nonneg, "metres of waypoint noise in scripted demos (human-like variation)"),
        K("timing_noise", 0.15, r.in_range(0.0, 0.9), "relative jitter of the expert's segment durations"),
        K("objects", "seen", r.one_of("seen", "unseen", "all"),
          "pick_place object variants drawn: 'seen' (3), 'unseen' (2) or 'all'"),
    ),
    "data": (
        K("num_demos", 20, r.positive_int, "few-shot task demos D kept (successful only)", tiny=5),
        K("demo_selection", "first", r.one_of("first", "spread"),
          "which successful expert episodes become D: 'first' (the first num_demos, in key order) or 'spread' "
          "(from the successes among the first sim.num_envs expert episodes, num_demos by farthest-point sampling of their "
          "TCP paths: demos that do different things; a departure: sim/collect.py select_demos)", inert="first"),
        K("play_steps", 6000, r.nonneg_int, "control steps of goal-agnostic play data D_P (5 min at 20 Hz)",
          tiny=1200),
        K("play_episode_steps", 200, r.positive_int, "play data is cut into episodes of this many steps", tiny=100),
        K("play_hold_orientation", 0.5, r.in_range(0.0, 1.0),
          "fraction of play segments that keep their orientation (pure translations, like the corrective "
          "clips; 0 = every segment turns to a random yaw)"),
        K("play_object_fraction", 0.6, r.in_range(0.0, 1.0),
          "fraction of play segments whose waypoint lies near the task's object, so that the gripper touches "
          "and moves it (the rest: anywhere in the play box); the paper's play 'interacts with objects' and "
          "gives no rate", inert=0.6),
        K("table_plane_z", 0.0, r.finite,
          "world z (metres) of the table's plane that aggregation/reproject.py reprojects the pivot frame "
          "through (the fidelity table's 'reproject' source, the reproject_pivot diagnostic, "
          "world_model.reproject_condition); the sim's table top is 0, a robot's is its table's height in the "
          "base frame", inert=0.0),
        K("context_frames", 2, r.positive_int, "p: clean context frames for the world model"),
        K("future_frames", 16, r.positive_int, "q: frames the world model predicts per call (2k: a clip in one call)",
          tiny=4),
        K("action_mode", "relative", r.one_of("relative", "absolute"),
          "policy actions: 'relative' (inv(T_t) @ T_target) or 'absolute'"),
        K("rotation_repr", "6d", r.one_of("6d", "quat"), "policy rotation: '6d' or 'quat'"),
    ),
    "tokenizer": (
        K("kind", "vae", r.one_of("vae", "pixels"),
          "'vae': the KL-VAE (the paper's latent model); 'pixels': no tokenizer, the world model works on the "
          "pixels in [-1, 1] (a departure; downsample, latent_channels and the training keys are unused; set "
          "world_model.patch_size for the tokens a frame, e.g. 8 at 64 px)", inert="vae"),
        K("downsample", 4, r.one_of(4, 8), "spatial factor image -> latent grid"),
        K("latent_channels", 8, r.positive_int, tiny=4),
        K("base_channels", 64, r.positive_int, tiny=16),
        K("kl_weight", 1e-6, r.nonneg),
        K("edge_weight", 0.1, r.nonneg, "image-gradient L1 term (perceptual-free sharpness)"),
        K("steps", 1500, r.positive_int, tiny=300),
        K("batch_size", 64, r.positive_int, tiny=16),
        K("learning_rate", 2e-4, r.positive),
        K("warmup_steps", 200, r.nonneg_int, tiny=20),
        K("recon", "l1", r.one_of("l1", "l2"), "per-pixel reconstruction loss"),
        K("weight_decay", 0.0, r.nonneg),
        K("ema_decay", 0.999, r.ema_decay, "EMA of the weights; the EMA weights are the ones used downstream",
          tiny=0.99),
        K("ema_bias_correction", True, r.boolean,
          "the EMA as the normalised average of the weights after each update (training/state.py); False: "
          "the plain EMA from the initialisation"),
        K("checkpoint_every", 0, r.nonneg_int, "steps between checkpoints; 0 = steps / 5 rounded up"),
    ),
    "world_model": (
        K("use_play_data", True, r.boolean, "False = the 'w/o play data' ablation"),
        K("patch_size", 2, r.positive_int, "latent patch side", tiny=4),
        K("hidden_size", 384, r.positive_int, tiny=128),
        K("depth", 8, r.positive_int, tiny=4),
        K("num_heads", 6, r.positive_int, tiny=4),
        K("mlp_ratio", 4.0, r.positive),
        K("condition", "action2image", r.one_of("action2image", "plucker"),
          "'action2image' ([dO, dD, g]) or 'plucker' ([o x d, d, g])"),
        K("condition_frame", "anchor", r.one_of("world", "anchor"),
          "vectors of the ray map in the 'world' (the paper) or the 'anchor' camera's frame"),
        K("ray_shift", "raw", r.one_of("unit", "raw"),
          "action2image's dD: 'unit' (the paper: a direction only, 0 for a pure translation) or 'raw' "
          "(d' - d: its length grows with the rotation)"),
        K("condition_source", "pose", r.one_of("pose", "action"),
          "the [t, q, g] placing each frame's camera: 'pose' (the frame's own) or 'action' (action[i], one "
          "step ahead of its image)"),
        K("target", "frame", r.one_of("frame", "residual"),
          "the DiT's target tokens: 'frame' (the frames' latents, the paper) or 'residual' (their difference "
          "from the last context frame's latent, over its RMS on the training windows: zero = copy the anchor)",
          inert="frame"),
        K("reproject_condition", False, r.boolean,
          "a departure: the condition also holds the last context frame's latent reprojected to each frame's "
          "camera through the table's plane (data.table_plane_z) and where that is valid "
          "(models/world_model.py reprojected_context); False = the paper's ray map alone", inert=False),
        K("cond_injection", "concat", r.one_of("concat", "add", "both"),
          "'concat' (channels), 'add' (after patch embedding) or 'both'"),
        K("attention", "full", r.one_of("full", "factorized"), "spatio-temporal or factorized attention"),
        K("attention_impl", "auto", r.one_of("auto", "xla"),
          "'auto' (cuDNN flash attention on a GPU in bf16, XLA otherwise) or 'xla'"),
        K("steps", 3000, r.positive_int, tiny=200),
        K("batch_size", 64, r.positive_int, tiny=16),
        K("learning_rate", 3e-4, r.positive),
        K("warmup_steps", 500, r.nonneg_int, tiny=20),
        K("weight_decay", 0.01, r.nonneg),
        K("grad_clip", 1.0, r.positive),
        K("ema_decay", 0.999, r.ema_decay, tiny=0.99),
        K("ema_bias_correction", True, r.boolean),
        K("timestep_sampling", "logit_normal", r.one_of("logit_normal", "uniform"), "'logit_normal' (SD3) or 'uniform'"),
        K("logit_mean", 0.0, r.finite),
        K("logit_std", 1.0, r.positive),
        K("loss_weighting", "none", r.one_of("none", "logit_normal"), "w(lambda)"),
        K("sampler", "euler", r.one_of("euler", "heun")),
        K("sample_steps", 8, r.positive_int),
        K("context_noise", 0.0, r.in_range(0.0, 1.0),
          "training only: each context frame noised to a lambda uniform in [0, this], the DiT told it "
          "(context-noise augmentation, GameNGen / DIAMOND); sampling keeps the context clean; 0 = the paper",
          inert=0.0),
        K("cond_dropout", 0.0, r.in_range(0.0, 0.5),
          "classifier-free guidance: train with the condition dropped for this fraction of clips"),
        K("guidance", 1.0, r.in_range(0.0, 10.0), "sample with v = v_null + guidance (v_cond - v_null); 1 = none"),
        K("dtype", "bfloat16", r.one_of("bfloat16", "float32"), "compute dtype; parameters stay float32",
          tiny="float32"),
        K("checkpoint_every", 0, r.nonneg_int, "0 = steps / 5 rounded up"),
        K("sample_every", 2000, r.positive_int, "steps between sample images (each a generation pass)", tiny=200),
    ),
    "synthesis": (
        K("num_samples", 1500, r.positive_int, "synthesised clips (before filtering)", tiny=64),
        K("deviation_steps", 8, r.positive_int, "k: deviation steps, then k recovery steps", tiny=4),
        K("min_angle_deg", 120.0, r.in_range(0.0, 180.0),
          "angle(v_d, next expert motion) >= this; 0 = the 'w/o Dir.' ablation"),
        K("rotation_deviation_deg", 0.0, r.in_range(0.0, 90.0), "optional rotational deviation (6-DoF tasks)"),
        K("deviation_scale_min", 1.0, r.in_range(0.01, 1.0),
          "each clip's step = the mean expert step x a scale uniform in [this, 1]; 1 (the paper): every "
          "clip the full k steps"),
        K("guidance", 0.0, r.in_range(0.0, 10.0),
          "classifier-free guidance the clips are sampled with; 0 = world_model.guidance (a sampling-time "
          "setting: changing it re-runs synthesis and what follows, not the world model's training)", inert=0.0),
        K("recovery_frames", "rollout", r.one_of("rollout", "mirror"),
          "the frames D_virtual holds at the recovery poses: 'rollout' (the paper: the world model's "
          "Î_{k+1..2k}) or 'mirror' (a departure: the deviation frames at the same poses in reverse, "
          "Î_{k-1..1}, then the real I_m at a'_2k; the filter still scores the rollout's own Î_2k; "
          "aggregation/virtual.py)", inert="rollout"),
        K("draws", 1, r.positive_int,
          "world-model samples of each clip, each with its own noise; recovery frame Î_{k+j} is taken from "
          "draw j mod draws and the deviation frames from the first (a departure: a clip's recovery frames "
          "no longer come from one sample, as a one-frame generator's do not; 1 = the paper, one sample "
          "a clip; at most deviation_steps; aggregation/synthesis.py)", inert=1),
        K("batch_size", 256, r.positive_int, "clips per batched world-model call", tiny=32),
        K("shard_size", 512, r.positive_int, "clips per shard written (restart skips complete shards)", tiny=64),
        K("continuation_steps", 15, r.nonneg_int,
          "expert steps after m appended to each D_virtual clip (>= policy.horizon - 1)"),
        K("ground_truth", True, r.boolean, "replay the simulator from sim_state at m (sim demos) for fidelity / P-R"),
        K("workspace", "sim", r.workspace,
          "box every deviation stays in: 'sim' (the task's reachable TCP box), 'none', or 'x0,y0,z0,x1,y1,z1' "
          "(metres, world frame) for your robot"),
    ),
    "filter": (
        K("encoder", "auto", r.one_of("auto", "dinov2", "tokenizer", "pixels"),
          "'auto' (dinov2 if weights given, else the fallback), 'dinov2', or a fallback name"),
        K("dinov2_weights", "", r.text, "path to facebook/dinov2-small model.safetensors ('' = none)"),
        K("fallback", "tokenizer", r.one_of("tokenizer", "pixels"), "encoder used without DINOv2 weights"),
        K("threshold", "mean", r.one_of("mean", "quantile", "fixed", "none"), "'none' = the 'w/o Filter' ablation"),
        K("quantile", 0.5, r.in_range(0.0, 1.0)),
        K("value", 0.0, r.finite),
        K("groups", "none", r.one_of("none", "phase"),
          "'none': one threshold for every clip (the paper); 'phase': the threshold computed within each "
          "1/phase_bins of the demos, by where the clip's pivot lies (a departure: aggregation/filtering.py)",
          inert="none"),
        K("phase_bins", 4, r.positive_int, "filter.groups='phase': how many parts of each demo", inert=4),
        K("reproject_views", 1, r.positive_int,
          "how many of the demo's real frames the reprojection of I_m through the table draws on (the fidelity "
          "table's reprojection sources, and reproject_pivot / wm_dagger_reproject, whose policies depend on this "
          "stage): I_m first, then, for the pixels I_m did not see, its neighbours I_{m-1}, I_{m+1}, I_{m-2}, "
          "... from their recorded poses, the nearest camera first (a departure; 1 = I_m alone)", inert=1),
        K("min_kept_fraction", 0.01, r.in_range(0.0, 1.0),
          "the filter stage stops when it keeps fewer than ceil(this x the clips) (0: never)"),
        K("batch_size", 256, r.positive_int, tiny=64),
        K("divergence", "auto", r.one_of("auto", "absolute"),
          "ground truth: a clip diverges below the tokenizer's own PSNR - divergence_margin_db ('auto') or "
          "below divergence_psnr ('absolute')"),
        K("divergence_margin_db", 6.0, r.positive),
        K("divergence_psnr", 22.0, r.positive),
        K("candidates", "pixels,tokenizer,dinov2", r.csv_of(("pixels", "tokenizer", "dinov2", "dinov2_random")),
          "encoders measured against the simulator's ground truth", tiny="pixels,tokenizer"),
    ),
    "policy": (
        K("horizon", 16, r.positive_int, "H: actions per predicted chunk"),
        K("execute_steps", 8, r.positive_int, "actions executed before re-planning"),
        K("head", "mse", r.one_of("mse", "flow"), "'mse' (the paper) or 'flow' (flow-matching head)"),
        K("flow_steps", 4, r.positive_int),
        K("use_proprio", False, r.boolean),
        K("image_roundtrip", False, r.boolean,
          "every image the policy sees, in training (demos and synthesised frames alike) and when acting, goes "
          "through the tokenizer's round trip decode(encode(x)) first, so real and generated frames come from "
          "one distribution (a departure from the paper; the tokenizer is saved with the policy)",
          inert=False),
        K("roundtrip_augment", False, r.boolean,
          "training only: every training episode whose images come from the camera (the demos, DAgger's "
          "episodes; not the D_virtual clips) is added a second time with its images through the tokenizer's "
          "round trip, so that the decoder's look is no cue only the synthesised recovery data carries; "
          "acting sees the raw frames (a departure from the paper; exclusive with image_roundtrip)",
          inert=False),
        K("ablation_ground_truth", True, r.boolean,
          "the nested runs the ablations are built from (methods with config overrides: w/o Play, w/o Dir.; "
          "stages/policy.py) replay the simulator for their fidelity diagnostics when synthesis.ground_truth "
          "does for the run; False leaves the replay out of those that synthesise their own clips: their "
          "frames, filter and training sets are the same, their synthesize and filter summaries lack the "
          "ground-truth figures, and each costs about 110 s less on a GPU (the replay and the filter's "
          "comparisons)", inert=True),
        K("encoder_channels", (32, 64, 128, 256), r.int_tuple, tiny=(16, 32, 64, 64)),
        K("hidden_size", 512, r.positive_int, tiny=256),
        K("steps", 3000, r.positive_int, tiny=600),
        K("batch_size", 128, r.positive_int, tiny=64),
        K("learning_rate", 3e-4, r.positive),
        K("warmup_steps", 300, r.nonneg_int, tiny=50),
        K("weight_decay", 1e-4, r.nonneg),
        K("augment_shift", 4, r.nonneg_int, "pixels of random shift augmentation"),
        K("color_jitter", 0.1, r.in_range(0.0, 1.0)),
        K("grad_clip", 1.0, r.positive),
        K("ema_decay", 0.999, r.ema_decay, "the EMA weights are the ones saved for acting", tiny=0.99),
        K("ema_bias_correction", True, r.boolean),
        K("checkpoint_every", 0, r.nonneg_int, "0 = steps / 5 rounded up"),
        K("dagger_rounds", 3, r.positive_int, "dagger_oracle: rounds of rollouts relabelled by the expert", tiny=1),
        K("dagger_episodes", 64, r.positive_int, "dagger_oracle: policy rollouts per round", tiny=8),
    ),
    "eval": (
        K("methods", methods.default_methods, r.csv_of(methods.names),
          "every method of the paper's tables the task supports (methods/)", tiny="bc,wm_dagger"),
        K("num_episodes", 256, r.positive_int, tiny=32),
        K("batch_size", 256, r.positive_int, "episodes stepped together (CPU: keep <= 256)", tiny=16),
        K("seed", 12345, r.nonneg_int, "initial states shared by every method"),
        K("num_videos", 4, r.nonneg_int, tiny=2),
        K("objects", "same", r.one_of("same", "seen", "unseen", "all"),
          "pick_place's object set in the evaluation episodes: 'same' (sim.objects, the demos' and play's) "
          "or another: 'unseen' with sim.objects='seen' is the paper's unseen-object columns (O4-O5)",
          inert="same"),
    ),
    "run": (
        K("stages", "all", r.all_or_csv_of(STAGES), "'all' or a comma-separated subset of the stages"),
        K("overwrite", False, r.boolean, "re-run a stage whose config changed (its old outputs are replaced)"),
        K("rerun", "", r.empty_or_csv_of(STAGES), "stages to build again though complete (repair a damaged one)"),
        K("compilation_cache", "", r.text,
          "directory of JAX's persistent compilation cache: compiled programs kept, so that a resumed run, a "
          "sweep's next cell or a re-run stage loads them instead of compiling (a relative path is under the "
          "workdir; '' = JAX's own setting, e.g. JAX_COMPILATION_CACHE_DIR; sweeps default to <sweep>/compile_cache where JAX has none)"),
        K("log_every", 50, r.positive_int, tiny=20),
        K("progress", True, r.boolean),
        K("wandb", False, r.boolean, "also log to Weights & Biases (pip install 'wmdagger_jax[wandb]')"),
        K("wandb_project", "wmdagger_jax", r.text),
    ),
}

# Keys holding a path to an input file: checked at start, so that a wrong path stops the run before
# any stage trains. An empty string means "not given". key -> what the file is.
FILE_KEYS: dict[str, str] = {
    "filter.dinov2_weights": "facebook/dinov2-small's model.safetensors, or '' for the fallback encoder",
}


def dotted(section: str, key: Key) -> str:
  return f"{section}.{key.name}" if section else key.name


def declared() -> dict[str, Key]:
  """{dotted name: Key} of every key."""
  return {dotted(s, k): k for s, keys in SECTIONS.items() for k in keys}


def inert_values() -> dict[str, Any]:
  """{dotted name: inert value} of the keys that have one (Key.inert)."""
  return {path: k.inert for path, k in declared().items() if k.inert is not _SAME}
