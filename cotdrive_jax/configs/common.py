"""The fields every forecaster config shares (big_vision style).

Every config file defines `get_config(arg=None) -> ml_collections.ConfigDict` and
`sweep(add)`. `arg` is the text after the colon of `--config configs/highd.py:ARG`: a
comma-separated list of `key=value` pairs and bare words (a bare word is `word=True`),
typed by ARG_DEFAULTS (cotdrive_jax.config_loader.parse_arg), e.g.

    --config configs/highd.py:tiny                  # the small variant (tests, smoke runs)
    --config highd:tiny,ensemble=3x3                # by name, plus a model override
    --config configs/highd.py --set train.epochs=2  # any field from the command line

`base_config` builds the fields every dataset shares (paper defaults: Adam, cosine
annealing with warm restarts from 1e-3 to 1e-5, 16 epochs, batch 64, alpha 0.5, gradient
clipping); each dataset file sets its folders, its task family and what to prepare.
`config.model` is `cotdrive_jax.model.model_config()`; train.py fills its data-dependent
fields (hist_steps, fut_steps, num_agents, text_dim) from the prepared windows' task and
the text features, so one config serves any prepared folder of its task family.
"""

from __future__ import annotations

import ml_collections

from cotdrive_jax.config_loader import parse_arg
from cotdrive_jax.model import model_config

# `arg` words every config understands (values are typed by these defaults).
ARG_DEFAULTS = {
    "tiny": False,  # small model, few steps: tests and smoke runs
    "ensemble": "",  # model.ensemble override: 0, 1, 2, 3, 3x2, 3x3
    "bf16": False,  # model.dtype = bfloat16 (default: "auto", bf16 where native)
    "epochs": 0,  # train.epochs override (0: the config's own)
}

ENSEMBLES = ("0", "1", "2", "3", "3x2", "3x3")


def base_config(*, name: str, task: str, windows: str, text: str, prepare: str,
                arg: str | None = None, size=None) -> ml_collections.ConfigDict:
    """The fields every dataset's config shares. `task` is "highway" or "urban".

    `size(c)`, when given, resizes the defaults (a dataset's own budget) before the `arg`
    variants and overrides (tiny, ensemble=, bf16, epochs=) apply, so those always win."""
    a = parse_arg(arg, **ARG_DEFAULTS)
    c = ml_collections.ConfigDict()
    c.name = name
    c.task = task  # task family the data must have (checked against the windows' meta)
    c.seed = 0

    c.data = ml_collections.ConfigDict()
    c.data.windows = windows  # prepared windows folder (meta.json + windows/*.npz)
    c.data.text = text  # teacher text dataset folder ({split}.jsonl + features/)
    c.data.feature_slug = ""  # features/<slug>/; "" = the only one there
    c.data.prepare = prepare  # how to make the folders above (shown when they are missing)
    c.data.worker_count = 0  # grain worker processes (0: a prefetch thread)
    # Read the train split's window fields into memory (only where they fit: ~4 KB a
    # window); False reads them memory-mapped from the store, page by page.
    c.data.in_memory = False
    # grain read threads gathering batches (0: the prefetch thread gathers them). The
    # train split's memory maps are read without readahead (store.advise_random), which
    # makes one thread enough at 7M windows; more help where each read waits long (a
    # network file system), and cost CPU the train step needs on a small machine.
    c.data.read_threads = 0
    c.data.prefetch = 2

    # Where F_s comes from. "teacher": the teacher's annotations (data.text). Issue 5 adds
    # "student": the fine-tuned student's annotations of the same windows (student_text).
    c.language = ml_collections.ConfigDict()
    c.language.source = "teacher"
    c.language.student_text = ""  # student annotation dataset folder (source="student")

    c.model = model_config()

    c.train = ml_collections.ConfigDict()
    c.train.epochs = 16
    c.train.batch_size = 64  # global: split over every device of every process
    c.train.steps_per_epoch = 0  # 0: one pass over the training windows
    c.train.lr = 1e-3  # SGDR peak (Adam)
    c.train.lr_min = 1e-5  # SGDR floor
    c.train.restart_epochs = 4.0  # cosine cycle length in epochs (a fraction is fine)
    c.train.b1 = 0.9
    c.train.b2 = 0.999
    c.train.clip_norm = 10.0  # global gradient-norm clip (CS-LSTM clips at 10)
    c.train.alpha = 0.5  # stage-2 loss: alpha * trajectory + (1 - alpha) * maneuver
    c.train.log_every = 50  # steps between train rows in metrics.jsonl / TensorBoard
    c.train.ckpt_every = 500  # steps between checkpoints (and one at every epoch end)
    c.train.keep = 3  # checkpoints kept (the best one is kept apart, in best/)
    c.train.progress = True  # tqdm bar
    c.train.max_steps = 0  # stop after this many steps in all (0: epochs * steps_per_epoch)
    c.train.devices = 0  # data-parallel over the first N devices (0: all; single process)

    c.eval = ml_collections.ConfigDict()
    c.eval.batch_size = 256
    c.eval.val_every = 1  # epochs between validations (and after the last); 0: never
    c.eval.val_windows = 0  # validate on N val windows spread over the split (0: all)
    # Best checkpoint by this val metric (lower is better): highway rmse_avg, urban wsade.
    c.eval.best_metric = "rmse_avg" if task == "highway" else "wsade"
    c.eval.top_k = 0  # modes for minADE_k / minFDE_k / MR_k (0: every mode)
    c.eval.figures = 4  # PNGs of predicted modes for this many test windows

    if size is not None and not a.tiny:
        size(c)
    if a.tiny:
        tiny(c)
    if a.ensemble:
        if a.ensemble not in ENSEMBLES:
            raise ValueError(f"ensemble={a.ensemble!r}; choose one of {ENSEMBLES}")
        c.model.ensemble = a.ensemble
    if a.bf16:
        c.model.dtype = "bfloat16"
    if a.epochs:
        c.train.epochs = a.epochs
    return c


def tiny(c: ml_collections.ConfigDict) -> None:
    """The small variant: a few-second model for tests and smoke runs."""
    m = c.model
    m.hidden = 16
    m.heads = 2
    m.interaction_layers = 1
    m.ensemble = "1"
    m.dec_hidden = 16
    m.cls_hidden = 8
    # float32, not "auto": a tiny run gains nothing from bf16, and its numbers (tests, the
    # export's 1e-5 parity gate) then agree on every machine; `:tiny,bf16` asks for bf16.
    m.dtype = "float32"
    c.train.epochs = 2
    c.train.batch_size = 8
    c.train.restart_epochs = 1
    c.train.log_every = 2
    c.train.ckpt_every = 4
    c.train.progress = False
    c.eval.batch_size = 16
    c.eval.figures = 2


def sweep_ensembles_and_ablations(add) -> None:
    """Every ensemble setting of the paper's ensemble table, then the component ablations
    of its component table (each from the default 3x2 ensemble)."""
    for e in ENSEMBLES:
        add(**{"model.ensemble": e})
    add(**{"model.use_language": False})
    add(**{"model.use_interaction": False})
    add(**{"model.cross": "mlp"})
    add(**{"model.decoder": "mlp"})


def strip_word(arg: str | None, word: str) -> str | None:
    """`arg` without the bare word `word` (a config's own arg, before base_config's)."""
    if not arg:
        return arg
    return ",".join(p for p in arg.split(",") if p.strip() != word) or None
