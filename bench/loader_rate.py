"""Batches per second that training's loader delivers, without the model.

    python bench/loader_rate.py --windows DIR [--in-memory] [--read-threads 8]
                                [--batches 300] [--batch-size 64]

The same source and loader as `cotdrive_jax.train` (the train split's model fields,
memory-mapped without readahead unless --in-memory or --readahead; no language input; a
global shuffle, so batches are random windows of the whole split), timed over --batches
batches after 5 warm-up batches. Prints one JSON line: windows/s the loader sustains.
Training is bound by the loader only where this is below the train step's own samples/s;
bench/scale.py runs it beside each training stage.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cotdrive_jax.data import forecast_inputs, pipeline  # noqa: E402
from cotdrive_jax.data.array_source import ArraySource  # noqa: E402


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--windows", required=True)
    p.add_argument("--in-memory", action="store_true")
    p.add_argument("--read-threads", type=int, default=0)
    p.add_argument("--readahead", action="store_true",
                   help="leave the kernel's readahead on (training turns it off)")
    p.add_argument("--batches", type=int, default=300)
    p.add_argument("--batch-size", type=int, default=64)
    args = p.parse_args(argv)
    arrays = forecast_inputs.forecast_arrays(args.windows, None, "train", text_dim=384,
                                             random_access=not args.readahead)
    if args.in_memory:
        arrays = forecast_inputs.in_memory(arrays)
    loader = pipeline.make_loader(ArraySource(arrays), batch_size=args.batch_size,
                                  shuffle=True, seed=0, num_epochs=None, shard_index=0,
                                  shard_count=1, prefetch=2, read_threads=args.read_threads)
    it = iter(loader)
    for _ in range(5):
        next(it)
    t0 = time.perf_counter()
    for _ in range(args.batches):
        next(it)
    seconds = time.perf_counter() - t0
    print(json.dumps({"windows": len(arrays["lat"]), "in_memory": args.in_memory,
                      "read_threads": args.read_threads, "readahead": args.readahead,
                      "batches": args.batches,
                      "windows_per_s": round(args.batches * args.batch_size / seconds, 1)}))


if __name__ == "__main__":
    main()
