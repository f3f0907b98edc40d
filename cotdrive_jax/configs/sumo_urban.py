"""SUMO urban scenes (ApolloScape format, 2 Hz) on the urban task (3 s -> 3 s).

    python -m cotdrive_jax.train --config configs/sumo_urban.py --workdir runs/sumo_urban/train
    python -m cotdrive_jax.train --config configs/sumo_urban.py:tiny --workdir /tmp/tiny

Simulate, prepare and annotate first (PREPARE).
"""

from cotdrive_jax.configs import common

PREPARE = "\n".join([
    "python -m cotdrive_jax.data.simulate urban --minutes 10 --seed 0 --out"
    " runs/sumo_urban/scenes",
    "python -m cotdrive_jax.data.prepare --source apolloscape --path"
    " runs/sumo_urban/scenes --task urban --out runs/sumo_urban/windows",
    "python -m cotdrive_jax.text.build_dataset --windows runs/sumo_urban/windows"
    " --teacher analytic --out runs/sumo_urban/text/urban --features",
])


def get_config(arg=None):
    c = common.base_config(name="sumo_urban", task="urban", windows="runs/sumo_urban/windows",
                              text="runs/sumo_urban/text/urban", prepare=PREPARE, arg=arg)
    return c


def sweep(add):
    common.sweep_ensembles_and_ablations(add)
