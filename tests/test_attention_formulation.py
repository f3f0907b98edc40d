"""The forecaster's rewritten hot spots against the formulations they replaced, copied here
as the references: forward outputs and gradients equal within 1e-5 (float32).

- model/layers.py: masked_attention's hand-written backward pass, single_query_attention,
  TransformerLayer.first_token, and model/interaction.py's target-only last layer, with
  padding masks that include frames where every agent is padding;
- model/layers.py: the LSTM cell's gates as one sigmoid (tanh(x) = 2 sigmoid(2x) - 1);
- model/ensemble.py: the TCN's taps as one matmul per layer, its last layer at t0 only."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from cotdrive_jax.model.ensemble import TCN
from cotdrive_jax.model.interaction import InteractionEncoder
from cotdrive_jax.model.layers import (
    F32,
    LSTM,
    SelfAttention,
    TransformerLayer,
    elu,
    masked_attention,
    mm,
    single_query_attention,
)
from tests.model_fixtures import tiny_config

TOL = 1e-5
FAST = {"xla_backend_optimization_level": 0}  # compile-bound test: compiles several times faster


def compiled(fn, *args):
    return jax.jit(fn).lower(*args).compile(FAST)(*args)


def reference_attention(q, k, v, key_mask, dtype):
    """masked_attention before the rewrite (autodiff through two einsums)."""
    scale = 1.0 / math.sqrt(q.shape[-1])
    logits = jnp.einsum("...qhd,...khd->...hqk", q.astype(dtype), k.astype(dtype),
                        preferred_element_type=F32) * scale
    m = key_mask[..., None, None, :]
    p = jax.nn.softmax(jnp.where(m, logits, -1e30), axis=-1)
    p = jnp.where(m, p, 0.0)
    return jnp.einsum("...hqk,...khd->...qhd", p.astype(dtype), v.astype(dtype),
                      preferred_element_type=F32)


def reference_self_attention(attn: SelfAttention, x, mask):
    *lead, n, d = x.shape
    q, k, v = jnp.split(attn.qkv(x), 3, axis=-1)
    shape = (*lead, n, attn.heads, d // attn.heads)
    o = reference_attention(q.reshape(shape), k.reshape(shape), v.reshape(shape), mask,
                            attn.dtype)
    return attn.out(o.reshape(*lead, n, d))


def reference_layer(layer: TransformerLayer, x, mask):
    x = layer.norm1(x + reference_self_attention(layer.attn, x, mask))
    return layer.norm2(x + layer.ffn(x))


def reference_interaction(enc: InteractionEncoder, x, valid):
    """InteractionEncoder before the rewrite: every layer over every agent."""
    tokens = enc.embed(jnp.swapaxes(x, 1, 2))
    mask = jnp.swapaxes(valid, 1, 2)
    for layer in enc.layers:
        tokens = reference_layer(layer, tokens, mask)
    return enc.out(tokens[:, :, 0])


def padding_mask(rng, shape):
    """~30% padding, agent 0 present at most steps; a few rows with every key padded."""
    mask = rng.random(shape) > 0.3
    mask[..., 0] |= rng.random(shape[:-1]) > 0.2
    mask[0, 0] = False  # a frame with every agent padding
    mask[-1, -1] = False
    return mask


def max_diff(a, b) -> float:
    """Largest absolute difference over matching leaves (numpy: no program per shape)."""
    return max(float(np.max(np.abs(np.asarray(x) - np.asarray(y))))
               for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True))


def test_masked_attention_equals_reference():
    rng = np.random.default_rng(0)
    b, f, n, heads, dh = 3, 5, 9, 4, 8
    q, k, v, g = (jnp.asarray(rng.normal(size=(b, f, n, heads, dh)), F32) for _ in range(4))
    mask = jnp.asarray(padding_mask(rng, (b, f, n)))

    def loss(fn, q, k, v):
        return jnp.sum(fn(q, k, v, mask, F32) * g)

    def out_and_grads(fn, *a):
        return fn(*a, mask, F32), jax.grad(lambda *a: loss(fn, *a), argnums=(0, 1, 2))(*a)

    (out, grads), ref = compiled(lambda *a: (out_and_grads(masked_attention, *a),
                                             out_and_grads(reference_attention, *a)), q, k, v)
    assert not np.isnan(np.asarray(out)).any()
    assert float(np.abs(np.asarray(out[0, 0])).max()) == 0.0  # all keys padded -> zeros
    assert max_diff((out, grads), ref) < TOL
    assert float(np.abs(np.asarray(grads[0][0, 0])).max()) == 0.0


def test_single_query_attention_equals_reference():
    rng = np.random.default_rng(1)
    b, n, heads, dh = 6, 9, 4, 8
    q, g = (jnp.asarray(rng.normal(size=(b, heads, dh)), F32) for _ in range(2))
    k, v = (jnp.asarray(rng.normal(size=(b, n, heads, dh)), F32) for _ in range(2))
    mask = jnp.asarray(padding_mask(rng, (b, n)))

    def ref(q, k, v):
        return reference_attention(q[:, None], k, v, mask, F32)[:, 0]

    def new(q, k, v):
        return single_query_attention(q, k, v, mask, F32)

    def out_and_grads(fn, *a):
        return fn(*a), jax.grad(lambda *a: jnp.sum(fn(*a) * g), argnums=(0, 1, 2))(*a)

    assert max_diff(*compiled(lambda *a: (out_and_grads(new, *a), out_and_grads(ref, *a)),
                              q, k, v)) < TOL


def perturbed(state, seed: int):
    """Every parameter moved by N(0, 0.1) (numpy: no RNG program to compile): nonzero
    biases, as after training. At initialisation the biases are zero, so a padding token
    is an exact zero vector and a frame without agents puts zeros into LayerNorm, whose
    1/sqrt(eps) scales gradients to ~1e6, where float32 rounding alone exceeds 1e-5."""
    rng = np.random.default_rng(seed)
    return jax.tree.map(lambda x: jnp.asarray(np.asarray(x) + 0.1 * rng.normal(size=x.shape),
                                              x.dtype), state)


def grads_fn(graphdef, new, ref):
    """jit((state, x) -> ((output, gradients of sum(sin(output)) for state and x) of `new`,
    the same of `ref`)): both formulations in one program, compiled once for every call."""

    def out_and_grads(fn, state, x):
        def loss(state, x):
            out = fn(nnx.merge(graphdef, state), x)
            return jnp.sum(jnp.sin(out)), out

        grads, out = jax.grad(loss, argnums=(0, 1), has_aux=True)(state, x)
        return out, grads

    cache = {}

    def run(state, x):
        if "fn" not in cache:
            both = jax.jit(lambda s, x: (out_and_grads(new, s, x), out_and_grads(ref, s, x)))
            cache["fn"] = both.lower(state, x).compile(FAST)
        return cache["fn"](state, x)

    return run


def test_interaction_encoder_equals_reference():
    """Two layers (a full TransformerLayer and the target-only last one, first_token), a
    frame without agents:
    equal within 1e-5 with trained-like parameters; at initialisation (zero biases, see
    `perturbed`) gradients reach ~1e6 and agree within 1e-5 of each leaf's largest value."""
    cfg = tiny_config(interaction_layers=2, num_agents=5, hist_steps=6)
    graphdef, init = nnx.split(InteractionEncoder(cfg, dtype=F32, rngs=nnx.Rngs(0)))
    rng = np.random.default_rng(3)
    valid = padding_mask(rng, (4, 6, 5)).transpose(0, 2, 1)  # (B, A, H)
    x = jnp.asarray(np.where(valid[..., None], rng.normal(size=(4, 5, 6, 20)), 0.0), F32)
    valid = jnp.asarray(valid)
    both = grads_fn(graphdef, lambda m, x: m(x, valid),
                    lambda m, x: reference_interaction(m, x, valid))
    new, ref = both(perturbed(init, 1), x)
    assert not np.isnan(np.asarray(new[0])).any()
    assert max_diff(new, ref) < TOL
    new, ref = both(init, x)
    for a, b in zip(jax.tree.leaves(new), jax.tree.leaves(ref), strict=True):
        a, b = np.asarray(a), np.asarray(b)
        assert np.max(np.abs(a - b)) <= TOL * max(1.0, float(np.max(np.abs(b))))


def test_jitted_vmapped_attention_equals_reference():
    """Under jit and vmap (the ensemble's members run vmapped): same numbers."""
    rng = np.random.default_rng(4)
    q, k, v = (jnp.asarray(rng.normal(size=(2, 3, 6, 2, 4)), F32) for _ in range(3))
    mask = jnp.asarray(padding_mask(rng, (3, 6)))

    def out_and_grads(fn, *a):
        def vmapped(*a):
            return jax.vmap(lambda q, k, v: fn(q, k, v, mask, F32))(*a)

        return vmapped(*a), jax.grad(lambda *a: jnp.sum(jnp.cos(vmapped(*a))),
                                     argnums=(0, 1, 2))(*a)

    assert max_diff(*compiled(lambda *a: (out_and_grads(masked_attention, *a),
                                          out_and_grads(reference_attention, *a)),
                              q, k, v)) < TOL


def reference_lstm_scan(lstm: LSTM, gates, modes=None):
    """LSTM.scan before the rewrite: sigmoid / tanh per gate."""
    wh = lstm.wh.kernel[...]
    *lead, t, g4 = gates.shape
    xs = jnp.moveaxis(gates.reshape(-1, t, g4), 1, 0)
    n, m = xs.shape[1], 1 if modes is None else modes.shape[0]
    zeros = jnp.zeros((n * m, lstm.n_hidden), F32)

    def step(carry, g):
        h, c = carry
        if modes is not None:
            g = (g[:, None] + modes[None]).reshape(n * m, g4)
        z = g + jnp.dot(h, wh, preferred_element_type=F32)
        i, f, u, o = jnp.split(z, 4, axis=-1)
        c = jax.nn.sigmoid(f) * c + jax.nn.sigmoid(i) * jnp.tanh(u)
        h = jax.nn.sigmoid(o) * jnp.tanh(c)
        return (h, c), h

    (h, _), hs = jax.lax.scan(step, (zeros, zeros), xs)
    out = tuple(lead) if modes is None else (*lead, m)
    hs = jnp.moveaxis(hs, 0, 1).reshape(*out, t, lstm.n_hidden)
    return hs, h.reshape(*out, lstm.n_hidden)


def test_lstm_scan_equals_reference():
    """25 steps, with and without per-mode terms (the decoder's), gates large enough to
    saturate."""
    rng = np.random.default_rng(6)
    graphdef, state = nnx.split(LSTM(6, 16, dtype=F32, rngs=nnx.Rngs(0)))
    state = perturbed(state, 2)
    gates = jnp.asarray(3.0 * rng.normal(size=(5, 25, 64)), F32)
    modes = jnp.asarray(rng.normal(size=(3, 64)), F32)

    def outputs(scan):
        def f(lstm, gates):
            return jnp.concatenate([jnp.concatenate([a.ravel(), b.ravel()])
                                    for a, b in (scan(lstm, gates), scan(lstm, gates, modes))])
        return f

    both = grads_fn(graphdef, outputs(LSTM.scan), outputs(reference_lstm_scan))
    assert max_diff(*both(state, gates)) < TOL


def reference_tcn(tcn: TCN, x, valid):
    """TCN.__call__ before the rewrite: one matmul per tap, every layer at every step."""
    y = elu(tcn.inp(x))
    h = y.shape[1]
    for d, w, bias in zip(tcn.dilations, tcn.conv_w, tcn.conv_b, strict=True):
        w = w[...]
        pad = jnp.pad(y, ((0, 0), ((tcn.kernel_size - 1) * d, 0), (0, 0)))
        z = sum(mm(pad[:, (tcn.kernel_size - 1 - j) * d:(tcn.kernel_size - 1 - j) * d + h],
                   w[j], tcn.dtype) for j in range(tcn.kernel_size))
        y = y + elu(z + bias[...])
    return tcn.head(y[:, -1])


def test_tcn_equals_reference():
    cfg = tiny_config(hist_steps=10, tcn_dilations=(1, 2, 4), cls_hidden=8)
    graphdef, state = nnx.split(TCN(cfg, dtype=F32, rngs=nnx.Rngs(0)))
    state = perturbed(state, 3)
    x = jnp.asarray(np.random.default_rng(7).normal(size=(5, 10, cfg.hidden)), F32)
    both = grads_fn(graphdef, lambda m, x: m(x, None), lambda m, x: reference_tcn(m, x, None))
    assert max_diff(*both(state, x)) < TOL
