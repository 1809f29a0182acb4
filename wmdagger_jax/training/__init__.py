"""Training: one fit loop for every model, and each model's training on top of it.

trainer.py     fit(model, make_loss, batches, FitConfig, ...): mesh, divisibility check, optimiser,
               replicated state, the compiled step, batches, checkpoints, NaN guard, EMA, saved weights.
tokenizer.py   the KL-VAE: train_tokenizer, load_tokenizer, encode_frames.
world_model.py the video DiT on latent windows: train_world_model, load_world_model, the held-out checks.
policy.py      the visuomotor policy: train_policy, load_policy, Policy.
params.py      init_module (one compiled initialisation), save_params, load_params.
state.py       TrainState (step, params, opt_state, ema_params), make_optimizer (AdamW, warm-up + cosine,
               global-norm clipping), ema_update, ema_decay_at (bias correction).
steps.py       make_train_step(loss_fn, optimizer, ...): one jitted, donated, NaN-guarded update.
checkpoint.py  Checkpointer: orbax CheckpointManager with resume, JSON metadata, fallback past damaged
               checkpoints, one-line disk-full errors.
loop.py        train_loop: resume, step, log, checkpoint, periodic hooks, stop on non-finite loss,
               checkpoint-and-stop on SIGTERM/SIGINT.
"""
