"""Export a training workdir's checkpoint as a PyTorch model folder.

    python -m cotdrive_jax.export --workdir TRAIN_WORKDIR --out DIR [--checkpoint best|latest]
    python -m cotdrive_jax.export --pretrained PRETRAINED_DIR --out DIR

Writes DIR/model.pt, model.safetensors, config.json, torch_model.py, torch_layers.py,
torch_ensemble.py, verify.json and README.md (export/workdir.py), after checking the
PyTorch twin against the JAX model on windows of the workdir's test split.
"""

from __future__ import annotations

import argparse
import sys

from cotdrive_jax.export.workdir import ParityError, export_workdir
from cotdrive_jax.forecaster_setup import quiet_libraries


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m cotdrive_jax.export",
                                description=__doc__.split("\n\n")[0])
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--workdir", help="a cotdrive_jax.train workdir")
    src.add_argument("--pretrained", help="a pretrained folder (python -m "
                     "cotdrive_jax.pretrained)")
    p.add_argument("--out", required=True, help="export folder (replaced if an earlier export)")
    p.add_argument("--checkpoint", default="best", choices=("best", "latest"))
    p.add_argument("--windows", type=int, default=64, help="test windows to verify on")
    args = p.parse_args(argv)


    quiet_libraries()
    try:
        res = export_workdir(args.workdir, args.out, which=args.checkpoint,
                             windows=args.windows, pretrained=args.pretrained)
    except (FileNotFoundError, FileExistsError, ValueError, KeyError, ParityError) as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from e
    ver, src = res["verify"], res["config"]["source"]
    print(f"exported {args.workdir or args.pretrained} ({src['checkpoint']} checkpoint, "
          f"step {src['step']}) "
          f"-> {res['out']}")
    print(f"verified on {ver['windows']} ({ver['dtype']}): max |torch - jax|")
    for k, row in ver["outputs"].items():
        print(f"  {k:22s} {row['max_abs_diff']:.2e}")
    for name, m in ver.get("metrics", {}).items():
        keys = [k for k in m if k.startswith(("rmse_", "ade", "fde"))][:7]
        print(f"  {name:6s} " + "  ".join(f"{k}={m[k]:.4f}" for k in keys))


if __name__ == "__main__":
    main()
