"""highD (German highways, 25 Hz drone tracks) on the highway task (5 Hz, 3 s -> 5 s).

    python -m cotdrive_jax.train --config configs/highd.py --workdir runs/highd/train
    python -m cotdrive_jax.train --config configs/highd.py:tiny --workdir /tmp/tiny

Needs the highD CSV files (not shipped); prepare the windows and Highway-Text first (PREPARE).
"""

import importlib.util
import sys
from pathlib import Path


def _common():
    name = "cotdrive_configs_common"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, Path(__file__).with_name("common.py"))
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return sys.modules[name]


PREPARE = "\n".join([
    "python -m cotdrive_jax.data.prepare --source highd --path /path/to/highD/data"
    " --task highway --out runs/highd/windows",
    "python -m cotdrive_jax.text.build_dataset --windows runs/highd/windows --teacher"
    " analytic --out runs/highd/text/highway --features",
])


def get_config(arg=None):
    c = _common().base_config(name="highd", task="highway", windows="runs/highd/windows",
                              text="runs/highd/text/highway", prepare=PREPARE, arg=arg)
    return c


def sweep(add):
    _common().sweep_ensembles_and_ablations(add)
