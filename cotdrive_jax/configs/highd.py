"""highD (German highways, 25 Hz drone tracks) on the highway task (5 Hz, 3 s -> 5 s).

    python -m cotdrive_jax.train --config configs/highd.py --workdir runs/highd/train
    python -m cotdrive_jax.train --config configs/highd.py:tiny --workdir /tmp/tiny

Needs the highD CSV files (not shipped); prepare the windows and Highway-Text first (PREPARE).
"""

from cotdrive_jax.configs import common

PREPARE = "\n".join([
    "python -m cotdrive_jax.data.prepare --source highd --path /path/to/highD/data"
    " --task highway --out runs/highd/windows",
    "python -m cotdrive_jax.text.build_dataset --windows runs/highd/windows --teacher"
    " analytic --out runs/highd/text/highway --features",
])


def get_config(arg=None):
    c = common.base_config(name="highd", task="highway", windows="runs/highd/windows",
                              text="runs/highd/text/highway", prepare=PREPARE, arg=arg)
    return c


def sweep(add):
    common.sweep_ensembles_and_ablations(add)
