"""Shared building blocks: Linear-ReLU-LayerNorm stacks, per-dimension scale, attention, asymmetric FFN."""
from __future__ import annotations

from typing import List, Optional, Sequence

import torch
import torch.nn.functional as F
from torch import nn


def linear_relu_ln(embed_dims: int, in_loops: int, out_loops: int, input_dims: Optional[int] = None) -> List[nn.Module]:
    """The LRL stack: `out_loops` x ({`in_loops` x [Linear, ReLU]}, LayerNorm); the first Linear takes `input_dims`.

    Returned as a flat list so that `nn.Sequential(*layers)` keeps the reference's parameter indices.
    """
    prev = embed_dims if input_dims is None else input_dims
    layers: List[nn.Module] = []
    for _ in range(out_loops):
        for _ in range(in_loops):
            layers += [nn.Linear(prev, embed_dims), nn.ReLU(inplace=True)]
            prev = embed_dims
        layers.append(nn.LayerNorm(embed_dims))
    return layers


class Scale(nn.Module):
    """Learnable per-dimension multiplier, initialised to `init` (one value per output dimension)."""

    def __init__(self, init: Sequence[float]):
        super().__init__()
        self.scale = nn.Parameter(torch.tensor(list(init), dtype=torch.float32))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.scale


class MultiheadAttention(nn.Module):
    """Batch-first multi-head attention with identity connection, as SparseDrive's `MultiheadFlashAttention`.

    * `key` defaults to `query` and `value` to `key`, both before positional embeddings are added;
    * `key_pos` defaults to `query_pos` when the shapes match;
    * output = identity + Dropout(attention), identity = the query before `query_pos` is added;
    * `dropout` is applied to the attention probabilities and to the output (the reference's `dropout=0.1`).

    Parameters use the packed layout `attn.in_proj_weight` (3D, D), `attn.in_proj_bias`, `attn.out_proj`.
    """

    def __init__(self, embed_dims: int, num_heads: int, dropout: float = 0.0):
        super().__init__()
        if embed_dims % num_heads:
            raise ValueError(f"embed_dims ({embed_dims}) must be divisible by num_heads ({num_heads})")
        self.embed_dims, self.num_heads, self.attn_drop = embed_dims, num_heads, dropout
        self.attn = _PackedAttention(embed_dims)
        self.dropout_layer = nn.Dropout(dropout)

    def forward(self, query: torch.Tensor, key: Optional[torch.Tensor] = None, value: Optional[torch.Tensor] = None,
                query_pos: Optional[torch.Tensor] = None, key_pos: Optional[torch.Tensor] = None,
                key_padding_mask: Optional[torch.Tensor] = None) -> torch.Tensor:
        """query (B, Nq, D); key, value (B, Nk, D); key_padding_mask (B, Nk), True = ignore. Returns (B, Nq, D)."""
        key = query if key is None else key
        value = key if value is None else value
        identity = query
        if key_pos is None and query_pos is not None and query_pos.shape == key.shape:
            key_pos = query_pos
        if query_pos is not None:
            query = query + query_pos
        if key_pos is not None:
            key = key + key_pos
        q, k, v = self.attn.project(query, key, value, self.num_heads)
        mask = None if key_padding_mask is None else ~key_padding_mask[:, None, None, :]
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask,
                                             dropout_p=self.attn_drop if self.training else 0.0)
        out = self.attn.out_proj(out.transpose(1, 2).flatten(2))
        return identity + self.dropout_layer(out)


class _PackedAttention(nn.Module):
    """Packed q/k/v in-projection (Xavier-uniform, zero bias) and the output projection."""

    def __init__(self, embed_dims: int):
        super().__init__()
        self.in_proj_weight = nn.Parameter(torch.empty(3 * embed_dims, embed_dims))
        self.in_proj_bias = nn.Parameter(torch.zeros(3 * embed_dims))
        self.out_proj = nn.Linear(embed_dims, embed_dims)
        nn.init.xavier_uniform_(self.in_proj_weight)
        nn.init.zeros_(self.out_proj.bias)

    def project(self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, heads: int):
        """(B, N, D) inputs -> three (B, heads, N, D / heads) tensors."""
        wq, wk, wv = self.in_proj_weight.chunk(3)
        bq, bk, bv = self.in_proj_bias.chunk(3)
        return [F.linear(x, w, b).unflatten(-1, (heads, -1)).transpose(1, 2)
                for x, w, b in ((q, wq, bq), (k, wk, bk), (v, wv, bv))]


def graph_attention(attn: MultiheadAttention, query: torch.Tensor, key: Optional[torch.Tensor] = None,
                    value: Optional[torch.Tensor] = None, query_pos: Optional[torch.Tensor] = None,
                    key_pos: Optional[torch.Tensor] = None, fc_before: Optional[nn.Module] = None,
                    fc_after: Optional[nn.Module] = None, **kwargs) -> torch.Tensor:
    """Self/cross attention between instances, decoupled when `fc_before`/`fc_after` are given.

    Decoupled (the det and motion heads): the attention runs at 2D on query' = cat[query, query_pos] and
    key' = cat[key, key_pos] (when a key is given), with value' = fc_before(value) (when a value is given);
    the residual inside `attn` therefore carries cat[query, query_pos], and fc_after maps the 2D result back to D.
    With neither key nor value (no history), key' = value' = query'. Not decoupled (the map head): positional
    embeddings are added inside `attn`.

    Args:
        query: (B, Nq, D). key, value: (B, Nk, D) or None. query_pos: (B, Nq, D). key_pos: (B, Nk, D) or None.
        fc_before: Linear(D, 2D, bias=False) or None. fc_after: Linear(2D, D, bias=False) or None.

    Returns:
        (B, Nq, D).
    """
    if fc_after is None:
        return attn(query, key, value, query_pos=query_pos, key_pos=key_pos, **kwargs)
    query = torch.cat([query, query_pos], dim=-1)
    if key is not None:
        key = torch.cat([key, key_pos], dim=-1)
    if value is not None:
        value = fc_before(value)
    return fc_after(attn(query, key, value, **kwargs))


class AsymmetricFFN(nn.Module):
    """Pre-norm FFN whose identity branch is a Linear on the *normalised* input.

    y = identity_fc(LN(x)) + Dropout(Linear_ff->D(Dropout(ReLU(Linear_in->ff(LN(x))))))

    Args:
        in_channels: input width (512 after a "cat"-residual DFA). embed_dims: output width D.
        feedforward_channels: hidden width. ffn_drop: both dropout rates.
    """

    def __init__(self, in_channels: int = 512, embed_dims: int = 256, feedforward_channels: int = 1024,
                 ffn_drop: float = 0.1):
        super().__init__()
        self.pre_norm = nn.LayerNorm(in_channels)
        self.layers = nn.Sequential(
            nn.Sequential(nn.Linear(in_channels, feedforward_channels), nn.ReLU(inplace=True), nn.Dropout(ffn_drop)),
            nn.Linear(feedforward_channels, embed_dims),
            nn.Dropout(ffn_drop),
        )
        # The reference compares feedforward_channels (not in_channels) with embed_dims to decide on the Linear.
        self.identity_fc = nn.Identity() if feedforward_channels == embed_dims else nn.Linear(in_channels, embed_dims)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (..., in_channels) -> (..., embed_dims)."""
        x = self.pre_norm(x)
        return self.identity_fc(x) + self.layers(x)
