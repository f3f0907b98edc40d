"""The one training stack of the forecaster (cotdrive_jax.train) and the student LM
(cotdrive_jax.lm.finetune).

    loop.py          the step loop: resume, NaN stop, progress bar, rows, validation, best,
                     checkpoints (a stack supplies a TrainTask and a Plan)
    checkpoints.py   orbax checkpoints of a run: the latest N (state, data iterator, loop
                     meta) and the best (parameters of the best validation)
    metrics_log.py   metrics.jsonl and TensorBoard event files, trimmed on resume

Nothing here knows a model: the stacks bring their state, steps, batches and rows.
"""
