"""NGSIM US-101 / I-80 on the highway task (5 Hz, 3 s -> 5 s), CS-LSTM's setting.

    python -m cotdrive_jax.train --config configs/ngsim.py --workdir runs/ngsim/train
    python -m cotdrive_jax.train --config configs/ngsim.py:tiny --workdir /tmp/tiny

Needs the NGSIM trajectory files (not shipped; or CS-LSTM's .mat files with --source cslstm_mat);
prepare the windows and Highway-Text first (PREPARE).
"""

from cotdrive_jax.configs import common

PREPARE = "\n".join([
    "python -m cotdrive_jax.data.prepare --source ngsim --path /path/to/ngsim --task"
    " highway --out runs/ngsim/windows",
    "python -m cotdrive_jax.text.build_dataset --windows runs/ngsim/windows --teacher"
    " analytic --out runs/ngsim/text/highway --features",
])


def get_config(arg=None):
    c = common.base_config(name="ngsim", task="highway", windows="runs/ngsim/windows",
                              text="runs/ngsim/text/highway", prepare=PREPARE, arg=arg)
    return c


def sweep(add):
    common.sweep_ensembles_and_ablations(add)
