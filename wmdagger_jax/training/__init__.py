"""Generic training machinery shared by the tokenizer, world-model and policy stages.

state.py       TrainState (step, params, opt_state, ema_params), make_optimizer (AdamW, warm-up + cosine,
               global-norm clipping), ema_update, ema_decay_at (bias correction).
steps.py       make_train_step(loss_fn, optimizer, ...): one jitted, donated, NaN-guarded update.
checkpoint.py  Checkpointer: orbax CheckpointManager with resume, JSON metadata, fallback past damaged
               checkpoints, one-line disk-full errors.
loop.py        train_loop: resume, step, log, checkpoint, periodic hooks, stop on non-finite loss,
               checkpoint-and-stop on SIGTERM/SIGINT.
"""
