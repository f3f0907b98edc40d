"""Export back to Hugging Face: save_hf folders load in transformers with our logits."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from flax import nnx

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")

from cotdrive_jax.lm.config import LMConfig  # noqa: E402
from cotdrive_jax.lm.export_hf import save_hf, to_hf_state_dict  # noqa: E402
from cotdrive_jax.lm.load import load_hf  # noqa: E402
from cotdrive_jax.lm.model import build_model  # noqa: E402
from tests.lm_tiny import flax_logits, padded_batch, tiny_hf, torch_logits, torch_model  # noqa: E402

TOL = 1e-4


def _perturb(model, seed=0):
    """Change every parameter (as fine-tuning would), so export cannot echo the source."""
    state = nnx.state(model, nnx.Param)
    leaves, tree = jax.tree.flatten(state)
    keys = jax.random.split(jax.random.key(seed), len(leaves))
    nnx.update(model, jax.tree.unflatten(tree, [
        x + 0.05 * jax.random.normal(k, x.shape) for x, k in zip(leaves, keys, strict=True)]))


@pytest.mark.parametrize("name", ["llama", "llama_tied", "qwen2", "gpt_neo", "phi"])
def test_save_hf_round_trip(name, tmp_path):
    model, cfg = load_hf(tiny_hf(name))
    _perturb(model)
    ids, mask = padded_batch(2)
    ours = flax_logits(model, ids, mask)
    out = save_hf(model, tmp_path / "export")
    sd = to_hf_state_dict(model)
    src = torch_model(tiny_hf(name)).state_dict()
    assert set(sd) == {k for k in src if not (cfg.tie_word_embeddings and k == "lm_head.weight")}
    ref = torch_logits(torch_model(out), ids, mask)
    diff = np.abs(ref - ours)[mask].max()
    assert diff < TOL, f"{name}: transformers on the export differs by {diff:.2e}"
    again, _ = load_hf(out)
    np.testing.assert_array_equal(flax_logits(again, ids, mask), ours)


def test_model_built_from_fields_exports(tmp_path):
    """An LMConfig without a source config.json writes one transformers understands."""
    cfg = LMConfig(model_type="llama", vocab_size=50, hidden_size=16, num_layers=2,
                   num_heads=2, num_kv_heads=1, head_dim=8, intermediate_size=24,
                   max_position_embeddings=32, rope_theta=500.0, tie_word_embeddings=True,
                   bos_token_id=1, eos_token_id=2, pad_token_id=0)
    model = build_model(cfg, rngs=nnx.Rngs(3))
    ids = np.array([[0, 0, 4, 9, 11], [3, 8, 1, 7, 40]])
    mask = ids > 0
    out = save_hf(model, tmp_path / "fresh")
    ref = torch_logits(torch_model(out), ids, mask)
    assert np.abs(ref - flax_logits(model, ids, mask))[mask].max() < TOL
    assert LMConfig.from_folder(out).replace(hf_config="") == cfg
