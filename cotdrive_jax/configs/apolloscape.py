"""ApolloScape trajectory on the urban task (2 Hz, 3 s -> 3 s; WSADE / WSFDE).

    python -m cotdrive_jax.train --config configs/apolloscape.py --workdir runs/apolloscape/train
    python -m cotdrive_jax.train --config configs/apolloscape.py:tiny --workdir /tmp/tiny

Needs the ApolloScape prediction txt files (not shipped); prepare windows and Urban-Text first.
"""

from cotdrive_jax.configs import common

PREPARE = "\n".join([
    "python -m cotdrive_jax.data.prepare --source apolloscape --path"
    " /path/to/apolloscape/prediction_train --task urban --out"
    " runs/apolloscape/windows",
    "python -m cotdrive_jax.text.build_dataset --windows runs/apolloscape/windows"
    " --teacher analytic --out runs/apolloscape/text/urban --features",
])


def get_config(arg=None):
    c = common.base_config(name="apolloscape", task="urban", windows="runs/apolloscape/windows",
                              text="runs/apolloscape/text/urban", prepare=PREPARE, arg=arg)
    return c


def sweep(add):
    common.sweep_ensembles_and_ablations(add)
