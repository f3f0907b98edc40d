"""PyTorch building blocks of the forecaster's twin (torch, stdlib only: see torch_model.py).

Layouts follow torch conventions: nn.Linear weights are (out, in), LayerNorms are
nn.LayerNorm. Ensemble members of one architecture are vectorised, never looped over:
their shared-input projections are one nn.Linear whose outputs are the members' outputs
side by side, their private layers are `MemberLinear` (weights (members, in, out), one
`torch.baddbmm`), their convolutions are grouped (groups = members). The exceptions are
the LSTMs: each is an nn.LSTM (oneDNN's fused RNN on CPU, far faster than a Python loop
over steps), so members and scales of the MS-LSTM are separate nn.LSTM calls.

Numerics that must equal the JAX model (cotdrive_jax/model/layers.py):
- LayerNorm epsilon 1e-6 (flax's default, torch's is 1e-5).
- LSTM gates i, f, g, o (nn.LSTM's order too) with ONE bias: bias_ih holds it, bias_hh is
  kept at zero and frozen (requires_grad False), so training it in torch cannot give the
  bias a doubled learning rate.
- Masked attention: masked keys weigh exactly 0; a query whose keys are all masked gets a
  zero output (JAX zeroes its probabilities), never NaN or the mean of the values.
"""

from __future__ import annotations

import functools
import logging
import math

import torch
import torch.nn.functional as F
from torch import nn

LN_EPS = 1e-6  # flax.nnx.LayerNorm's epsilon
NEG = -1e30  # additive mask of a masked key (the JAX model's select value)


def elu(x: torch.Tensor) -> torch.Tensor:
    return F.elu(x)


@functools.cache
def cpu_has_bf16_lstm() -> bool:
    """Does oneDNN run nn.LSTM under a bf16 CPU autocast here? (No on CPUs without native
    bf16, e.g. AVX2-only or AVX-512 without BF16, or under ONEDNN_MAX_CPU_ISA=AVX2: it has
    no bf16 LSTM primitive there and raises.) Probed once per process on a tiny LSTM."""
    probe = nn.LSTM(2, 2, batch_first=True)
    try:
        with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
            probe(torch.zeros(1, 1, 2))
    except RuntimeError as e:
        logging.getLogger(__name__).info(
            "this CPU's oneDNN has no bf16 LSTM (%s): under bf16 autocast the LSTMs run in "
            "float32, every other matmul in bf16", str(e).split(".")[0])
        return False
    return True


class LSTM(nn.LSTM):
    """nn.LSTM that keeps working under a bf16 CPU autocast where oneDNN has no bf16 LSTM:
    there it runs in float32 (autocast off for this call) and returns float32, which the
    bf16 ops after it take as usual. Elsewhere it is nn.LSTM unchanged."""

    def forward(self, x, hx=None):
        if (x.device.type == "cpu" and torch.is_autocast_enabled("cpu")
                and torch.get_autocast_dtype("cpu") == torch.bfloat16
                and not cpu_has_bf16_lstm()):
            with torch.autocast("cpu", enabled=False):
                hx = None if hx is None else tuple(h.float() for h in hx)
                return super().forward(x.float(), hx)
        return super().forward(x, hx)


def make_lstm(n_in: int, n_hidden: int) -> nn.LSTM:
    """One-layer batch-first nn.LSTM with a single (input-side) bias, as the JAX LSTM."""
    lstm = LSTM(n_in, n_hidden, batch_first=True)
    with torch.no_grad():
        lstm.bias_hh_l0.zero_()
    lstm.bias_hh_l0.requires_grad_(False)
    return lstm


class MLP(nn.Module):
    """nn.Linear layers of `sizes` with ELU between them (and after the last if final_act)."""

    def __init__(self, sizes, *, final_act: bool = False):
        super().__init__()
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(sizes[:-1], sizes[1:],
                                                                     strict=True))
        self.final_act = final_act

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n = len(self.layers)
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i < n - 1 or self.final_act:
                x = elu(x)
        return x


class MemberLinear(nn.Module):
    """Per-member linear layers: x (K, N, in) -> (K, N, out) in one batched matmul.

    weight (K, in, out) (already the right way round for bmm), bias (K, out)."""

    def __init__(self, members: int, n_in: int, n_out: int):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(members, n_in, n_out))
        self.bias = nn.Parameter(torch.zeros(members, n_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias.unsqueeze(1), x, self.weight)


class MemberMLP(nn.Module):
    """MLP of MemberLinear layers (ELU between them) over x (K, N, in)."""

    def __init__(self, members: int, sizes):
        super().__init__()
        self.layers = nn.ModuleList(MemberLinear(members, a, b)
                                    for a, b in zip(sizes[:-1], sizes[1:], strict=True))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i < len(self.layers) - 1:
                x = elu(x)
        return x


class MemberLayerNorm(nn.Module):
    """Per-member LayerNorm over x (K, ..., d): weight, bias (K, d)."""

    def __init__(self, members: int, d: int):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(members, d))
        self.bias = nn.Parameter(torch.zeros(members, d))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shape = (x.shape[0],) + (1,) * (x.dim() - 2) + (x.shape[-1],)
        y = F.layer_norm(x, x.shape[-1:], eps=LN_EPS)
        return y * self.weight.view(shape) + self.bias.view(shape)


def key_mask(valid: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """valid (N, Nk) bool -> additive SDPA mask (N, 1, 1, Nk) in `like`'s dtype."""
    zero = torch.zeros((), dtype=like.dtype, device=like.device)
    neg = torch.full((), NEG, dtype=like.dtype, device=like.device)
    return torch.where(valid, zero, neg)[:, None, None, :]


def masked_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor,
                     valid: torch.Tensor) -> torch.Tensor:
    """q (N, Nq, heads, dh), k/v (N, Nk, heads, dh), valid (N, Nk) bool -> (N, Nq, heads, dh).

    SDPA with an additive -1e30 mask gives masked keys weight exactly 0 whenever one key is
    valid; a row with no valid key would average the values, so it is zeroed (JAX: 0)."""
    q, k, v = (t.transpose(1, 2) for t in (q, k, v))  # (N, heads, n, dh)
    o = F.scaled_dot_product_attention(q, k, v, attn_mask=key_mask(valid, q))
    any_valid = valid.any(-1).to(o.dtype)[:, None, None, None]
    return (o * any_valid).transpose(1, 2)


class SelfAttention(nn.Module):
    """Masked multi-head self-attention over axis 1 of x (N, n, d); qkv fused (q | k | v)."""

    def __init__(self, d: int, heads: int):
        super().__init__()
        self.qkv = nn.Linear(d, 3 * d)
        self.out = nn.Linear(d, d)
        self.heads = heads

    def forward(self, x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        n_, n, d = x.shape
        q, k, v = self.qkv(x).view(n_, n, 3, self.heads, d // self.heads).unbind(2)
        return self.out(masked_attention(q, k, v, valid).reshape(n_, n, d))


class TransformerLayer(nn.Module):
    """Post-LN: x = LN(x + MHA(x)); x = LN(x + FFN(x)), masked over axis 1 of x (N, n, d)."""

    def __init__(self, d: int, heads: int, ffn: int):
        super().__init__()
        self.attn = SelfAttention(d, heads)
        self.norm1 = nn.LayerNorm(d, eps=LN_EPS)
        self.ffn = MLP((d, ffn, d))
        self.norm2 = nn.LayerNorm(d, eps=LN_EPS)

    def forward(self, x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        x = self.norm1(x + self.attn(x, valid))
        return self.norm2(x + self.ffn(x))


class MemberSelfAttention(nn.Module):
    """SelfAttention with per-member weights over x (K, N, n, d); valid (N, n) shared."""

    def __init__(self, members: int, d: int, heads: int):
        super().__init__()
        self.qkv = MemberLinear(members, d, 3 * d)
        self.out = MemberLinear(members, d, d)
        self.heads = heads

    def forward(self, x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        k_, n_, n, d = x.shape
        qkv = self.qkv(x.reshape(k_, n_ * n, d))
        q, k, v = qkv.view(k_ * n_, n, 3, self.heads, d // self.heads).unbind(2)
        att = masked_attention(q, k, v, valid.repeat(k_, 1))
        return self.out(att.reshape(k_, n_ * n, d)).view(k_, n_, n, d)


class MemberTransformerLayer(nn.Module):
    """TransformerLayer with per-member weights over x (K, N, n, d); valid (N, n) shared."""

    def __init__(self, members: int, d: int, heads: int, ffn: int):
        super().__init__()
        self.attn = MemberSelfAttention(members, d, heads)
        self.norm1 = MemberLayerNorm(members, d)
        self.ffn = MemberMLP(members, (d, ffn, d))
        self.norm2 = MemberLayerNorm(members, d)

    def forward(self, x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        k_, n_, n, d = x.shape
        x = self.norm1(x + self.attn(x, valid))
        flat = x.view(k_, n_ * n, d)
        return self.norm2(flat + self.ffn(flat)).view(k_, n_, n, d)


def fan_in_uniform_(t: torch.Tensor, fan_in: int) -> None:
    """Variance 1/fan_in, uniform (the JAX model's initialiser)."""
    bound = math.sqrt(3.0 / max(1, fan_in))
    with torch.no_grad():
        t.uniform_(-bound, bound)
