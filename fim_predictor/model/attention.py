"""Attention building blocks shared by the encoders and decoders (pre-norm transformer layers)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def mlp(in_dim: int, hidden: int, out_dim: int, *, layers: int = 2) -> nn.Sequential:
    """A ``layers``-deep MLP with LayerNorm + ReLU between the linear maps (none after the last)."""
    mods: list[nn.Module] = []
    dim = in_dim
    for _ in range(layers - 1):
        mods += [nn.Linear(dim, hidden), nn.LayerNorm(hidden), nn.ReLU(inplace=True)]
        dim = hidden
    mods.append(nn.Linear(dim, out_dim))
    return nn.Sequential(*mods)


def attention_mask(
    key_valid: torch.Tensor | None,
    bias: torch.Tensor | None,
    num_heads: int,
    num_queries: int,
    dtype: torch.dtype = torch.float32,
) -> torch.Tensor | None:
    """An additive float mask ``[B, heads, Lq, Lk]`` from a key padding mask and an optional bias.

    Args:
        key_valid: ``[B, Lk]`` bool, True for real keys (every row must have one).
        bias: ``[B, heads, Lq, Lk]`` float bias, or None.
        num_heads: Heads.
        num_queries: ``Lq``.
        dtype: dtype of the mask (that of the queries).

    Returns:
        The mask, or None when there is neither padding nor bias.
    """
    if key_valid is None:
        return None if bias is None else bias.to(dtype)
    pad = torch.zeros(key_valid.shape, dtype=dtype, device=key_valid.device)  # [B, Lk]
    pad = pad.masked_fill(~key_valid, float("-inf"))[:, None, None, :]  # [B, 1, 1, Lk]
    if bias is None:
        return pad.expand(-1, num_heads, num_queries, -1)  # [B, heads, Lq, Lk]
    return bias.to(dtype) + pad  # [B, heads, Lq, Lk]


class MultiHeadAttention(nn.Module):
    """Multi-head attention over ``[B, L, C]`` sequences with an additive mask (padding and/or bias).

    Args:
        dim: ``C``.
        num_heads: Heads (``C`` must divide evenly).
        dropout: Attention dropout (training only).
    """

    def __init__(self, dim: int, num_heads: int, dropout: float = 0.0) -> None:
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"dim {dim} must be a multiple of num_heads {num_heads}")
        self.num_heads = num_heads
        self.dropout = dropout
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.out = nn.Linear(dim, dim)

    def forward(
        self,
        query: torch.Tensor,
        key: torch.Tensor,
        *,
        key_valid: torch.Tensor | None = None,
        bias: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Attend ``query [B, Lq, C]`` to ``key [B, Lk, C]`` (keys are also the values).

        Args:
            query: ``[B, Lq, C]``.
            key: ``[B, Lk, C]``.
            key_valid: ``[B, Lk]`` bool padding mask (True = attend); each row needs one True.
            bias: ``[B, heads, Lq, Lk]`` additive attention bias.

        Returns:
            ``[B, Lq, C]``.
        """
        return self.attend(query, self.project_kv(key), key_valid=key_valid, bias=bias)

    def project_kv(self, key: torch.Tensor) -> torch.Tensor:
        """``[..., C]`` keys -> ``[..., 2C]`` their key and value projections (per token, any leading shape)."""
        return self.kv(key)

    def attend(
        self,
        query: torch.Tensor,
        kv: torch.Tensor,
        *,
        key_valid: torch.Tensor | None = None,
        bias: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Attend ``query [B, Lq, C]`` to already projected keys/values ``kv [B, Lk, 2C]`` (:meth:`project_kv`).

        Args:
            query: ``[B, Lq, C]``.
            kv: ``[B, Lk, 2C]`` from :meth:`project_kv`.
            key_valid: ``[B, Lk]`` bool padding mask (True = attend); each row needs one True.
            bias: ``[B, heads, Lq, Lk]`` additive attention bias.

        Returns:
            ``[B, Lq, C]``.
        """
        b, lq, c = query.shape
        lk = kv.shape[1]
        h = self.num_heads
        q = self.q(query).view(b, lq, h, c // h).transpose(1, 2)  # [B, h, Lq, C/h]
        k, v = kv.reshape(b, lk, 2, h, c // h).permute(2, 0, 3, 1, 4)  # [B, h, Lk, C/h] each
        mask = attention_mask(key_valid, bias, h, lq, q.dtype)  # [B, h, Lq, Lk] or None
        out = F.scaled_dot_product_attention(
            q, k, v, attn_mask=mask, dropout_p=self.dropout if self.training else 0.0
        )  # [B, h, Lq, C/h]
        return self.out(out.transpose(1, 2).reshape(b, lq, c))  # [B, Lq, C]


class TransformerLayer(nn.Module):
    """Pre-norm attention (self when ``memory`` is None, else cross) + feed-forward, both residual.

    Args:
        dim: ``C``.
        num_heads: Heads.
        dropout: Dropout of attention and feed-forward.
        ff_mult: Feed-forward width multiplier.
        cross: Cross-attention (a separate LayerNorm for the memory); False: self-attention only.
    """

    def __init__(self, dim: int, num_heads: int, dropout: float = 0.0, ff_mult: int = 2, *, cross: bool = True) -> None:
        super().__init__()
        self.norm_q = nn.LayerNorm(dim)
        self.norm_kv = nn.LayerNorm(dim) if cross else None
        self.attn = MultiHeadAttention(dim, num_heads, dropout)
        self.norm_ff = nn.LayerNorm(dim)
        self.ff = nn.Sequential(
            nn.Linear(dim, ff_mult * dim), nn.ReLU(inplace=True), nn.Dropout(dropout), nn.Linear(ff_mult * dim, dim)
        )
        self.drop = nn.Dropout(dropout)

    def forward(
        self,
        x: torch.Tensor,
        memory: torch.Tensor | None = None,
        *,
        key_valid: torch.Tensor | None = None,
        bias: torch.Tensor | None = None,
        memory_pos: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Update ``x [B, Lq, C]``.

        Args:
            x: ``[B, Lq, C]`` queries.
            memory: ``[B, Lk, C]`` keys/values (None: self-attention over ``x``).
            key_valid: ``[B, Lk]`` bool padding mask of the keys.
            bias: ``[B, heads, Lq, Lk]`` attention bias.
            memory_pos: ``[B, Lk, C]`` positional encoding added to the (normalised) keys/values.

        Returns:
            ``[B, Lq, C]``.
        """
        q = self.norm_q(x)  # [B, Lq, C]
        if memory is None:
            kv = q if memory_pos is None else q + memory_pos  # [B, Lq, C]
            projected = self.attn.project_kv(kv)  # [B, Lq, 2C]
        else:
            projected = self.project_memory(memory, memory_pos)  # [B, Lk, 2C]
        return self._update(x, q, projected, key_valid=key_valid, bias=bias)  # [B, Lq, C]

    def project_memory(self, memory: torch.Tensor, memory_pos: torch.Tensor | None = None) -> torch.Tensor:
        """The memory-only part of :meth:`forward`: ``[..., C]`` memory tokens -> ``[..., 2C]`` keys/values.

        LayerNorm of the memory (+ ``memory_pos``), then the key/value projection, token by token, so it may be
        computed once per distinct memory token and gathered; :meth:`attend_projected` finishes the layer.

        Args:
            memory: ``[..., C]`` memory tokens (any leading shape).
            memory_pos: Positional encoding broadcastable to ``memory``, added after the LayerNorm, or None.

        Returns:
            ``[..., 2C]`` projected keys and values.
        """
        if self.norm_kv is None:
            raise ValueError("this layer was built for self-attention (cross=False) but got a memory")
        kv = self.norm_kv(memory)  # [..., C]
        if memory_pos is not None:
            kv = kv + memory_pos  # [..., C]
        return self.attn.project_kv(kv)  # [..., 2C]

    def attend_projected(
        self,
        x: torch.Tensor,
        projected: torch.Tensor,
        *,
        key_valid: torch.Tensor | None = None,
        bias: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """:meth:`forward` with a memory already through :meth:`project_memory` (the same result).

        Args:
            x: ``[B, Lq, C]`` queries.
            projected: ``[B, Lk, 2C]`` = ``project_memory(memory, memory_pos)``.
            key_valid: ``[B, Lk]`` bool padding mask of the keys.
            bias: ``[B, heads, Lq, Lk]`` attention bias.

        Returns:
            ``[B, Lq, C]``.
        """
        return self._update(x, self.norm_q(x), projected, key_valid=key_valid, bias=bias)  # [B, Lq, C]

    def _update(
        self,
        x: torch.Tensor,
        q: torch.Tensor,
        projected: torch.Tensor,
        *,
        key_valid: torch.Tensor | None,
        bias: torch.Tensor | None,
    ) -> torch.Tensor:
        """Residual attention of the normalised queries ``q`` over ``projected`` keys/values, then the FF."""
        x = x + self.drop(self.attn.attend(q, projected, key_valid=key_valid, bias=bias))  # [B, Lq, C]
        return x + self.drop(self.ff(self.norm_ff(x)))  # [B, Lq, C]
