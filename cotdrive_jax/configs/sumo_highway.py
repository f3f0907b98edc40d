"""SUMO highway scenes (highD format) on the highway task: the embedded default.

    python -m cotdrive_jax.main --workdir runs/sumo_highway     # makes the data, then trains
    python -m cotdrive_jax.train --config configs/sumo_highway.py --workdir runs/sumo_highway/train
    python -m cotdrive_jax.train --config configs/sumo_highway.py:paper --workdir ...  # full size

The default is sized for the main job on a 2-core CPU without native bf16 (training +
evaluation in about 4 minutes in float32; see SIZE below); `:paper` is the paper's setting
(hidden 64, 3 interaction layers, ensemble 3x2, 16 epochs of every training window).
"""

from cotdrive_jax.configs import common

PREPARE = "\n".join([
    "python -m cotdrive_jax.main --workdir runs/sumo_highway",
    "(or step by step:",
    "python -m cotdrive_jax.data.simulate highway --minutes 5 --seed 0 --out"
    " runs/sumo_highway/scenes",
    "python -m cotdrive_jax.data.prepare --source highd --path"
    " runs/sumo_highway/scenes --task highway --out runs/sumo_highway/windows",
    "python -m cotdrive_jax.text.build_dataset --windows runs/sumo_highway/windows"
    " --teacher analytic --out runs/sumo_highway/text/highway --features)",
])


def get_config(arg=None):
    a = common.parse_arg(arg, lazy=True, paper=False)
    c = common.base_config(name="sumo_highway", task="highway",
                           windows="runs/sumo_highway/windows",
                           text="runs/sumo_highway/text/highway", prepare=PREPARE,
                           arg=common.strip_word(arg, "paper"),
                           size=None if a.paper else size_for_main_job)
    return c


def size_for_main_job(c):
    """SIZE: the main job's budget on 2 CPU cores (measured numbers in the README)."""
    m = c.model
    m.hidden = 32
    m.heads = 4
    m.interaction_layers = 1
    m.ensemble = "3"  # MS-LSTM + TCN + attention, one member each
    m.dec_hidden = 32  # the per-mode decoder LSTM dominates the step time
    m.cls_hidden = 16
    # 3 epochs in one cosine cycle: 3.5 min on 2 AVX2 cores in float32 (the whole job's
    # 20-minute budget on a CPU without native bf16).
    c.train.epochs = 3
    c.train.restart_epochs = 3
    c.train.ckpt_every = 1000
    c.train.log_every = 50
    c.eval.val_windows = 1024


def sweep(add):
    common.sweep_ensembles_and_ablations(add)
