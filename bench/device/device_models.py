"""Config + tokenizer folders of the GPU bench's two models (no weights).

MiniLM-L6 (the text encoder) and SmolLM2-135M (the student): the copies carried in
bench/device/wheels/models (`run.sh --prepare` writes them), else the installed package's
own; the bench builds random weights of their shapes.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from cotdrive_jax.io_utils import atomic_dir, write_json

HERE = Path(__file__).resolve().parent
MODELS = Path(os.environ.get("COTDRIVE_DEVICE_MODELS") or HERE / "wheels" / "models")


def minilm_folder() -> Path:
    """Config + tokenizer of MiniLM-L6: the carried copy, else the shipped package's."""
    # why: the encoder module loads JAX, which a stage process imports only after
    # run_stage has set JAX_PLATFORMS and the grain stand-in (see device_bench.py)
    from cotdrive_jax.text.encoder import shipped_model_dir

    carried = MODELS / "minilm"
    if (carried / "config.json").is_file():
        return carried
    try:
        return shipped_model_dir()
    except FileNotFoundError as e:
        raise SystemExit(f"device_bench: no MiniLM config/tokenizer ({carried} is missing and "
                         f"{e}); run bench/device/run.sh --prepare where it is installed") from e


def smollm2_folder(smoke: bool) -> Path | None:
    """Config + tokenizer of the shipped SmolLM2: the carried skeleton, else one built
    from the installed GGUF (the smoke run falls back to None: MiniLM's tokenizer)."""
    carried = MODELS / "smollm2"
    if (carried / "config.json").is_file():
        return carried
    if smoke:
        return None
    from cotdrive_jax.lm.gguf import cache_root  # why: as minilm_folder's import (JAX)

    try:
        return smollm2_skeleton(cache_root() / "device-bench-smollm2")
    except FileNotFoundError as e:
        raise SystemExit(f"device_bench: no SmolLM2 config/tokenizer ({carried} is missing and "
                         f"{e}); run bench/device/run.sh --prepare where it is installed") from e


def smollm2_skeleton(dest: Path) -> Path:
    """`dest`: config.json, generation_config.json and the tokenizer of the shipped GGUF
    (read from its metadata; no weights). Kept when it is already there."""
    from cotdrive_jax.lm import gguf as lmgguf  # why: as minilm_folder's import (JAX)

    path = lmgguf.shipped_smollm2_gguf()
    stamp = {"source": path.name, "bytes": path.stat().st_size}
    if (dest / "skeleton.json").is_file() and json.loads(
            (dest / "skeleton.json").read_text()).get("bytes") == stamp["bytes"]:
        return dest
    _, config = lmgguf.read_metadata(lmgguf._open(path), path)
    with atomic_dir(dest) as tmp:
        write_json(tmp / "config.json", config)
        write_json(tmp / "generation_config.json", {
            k: config[k] for k in ("bos_token_id", "eos_token_id", "pad_token_id")})
        lmgguf._save_tokenizer(path, tmp)
        write_json(tmp / "skeleton.json", {**stamp, "note": "config and tokenizer only; "
                                           "bench/device builds random weights of this shape"})
    return dest
