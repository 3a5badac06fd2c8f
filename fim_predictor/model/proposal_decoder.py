"""Proposal decoder: anchor-free queries regress L proposals.

Proposal decoder: anchor-free proposal queries read the reasoning tokens (and the context) and regress
``L`` trajectory proposals.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from fim_predictor.model.attention import TransformerLayer, mlp
from fim_predictor.model.config import DecoderConfig, EncoderConfig
from fim_predictor.model.context_encoder import Context
from fim_predictor.model.qirl_head import Reasoning

POSITION_SCALE = 10.0  # metres; GRT positions are divided by this before their MLP


@dataclass
class Proposals:
    """Decoded proposals.

    Attributes:
        trajectories: ``[B, L, Tf, 2]`` metres, target frame.
        features: ``[B, L, C]`` the final proposal queries (for the probability head without refinement and
            as the mode features of the refinement).
    """

    trajectories: torch.Tensor
    features: torch.Tensor


class ProposalDecoder(nn.Module):
    """Anchor-free proposal queries and the proposal regression head.

    Anchor-free proposal queries, one ``[C]`` query per proposal (``[L, C]``, expanded over time by the
    regression head, which outputs all ``Tf`` steps at once).

    GRT encoding: each reasoning token and its GRT position go through MLPs that are summed and fused,
    ``e = fuse(MLP(token) + MLP(position / 10 m))``, plus a learned step embedding. With QIRL the tokens are grid
    tokens and the positions cell centres, so ``e`` is a function of the cell alone: it is computed once per
    grid cell and gathered along the GRTs (exactly the same values, ``L * S / (H * W)`` times cheaper).

    Query of proposal ``l``: with reasoning, a learnable query ``[C]`` (shared by all proposals, since ``L``
    differs between training and evaluation) plus the max-pool of its GRT's ``e``, so each query is anchored
    on nothing but its own GRT; without reasoning (``reasoner="none"``) a learnable ``[L, C]`` query. It
    cross-attends to the context (``proposal_context_attention``; always for ``none``), then to its own GRT's
    fused tokens; an MLP regresses ``[Tf, 2]`` (times ``decoder.output_scale`` metres).

    Args:
        decoder: Decoder settings.
        encoder: Encoder settings (heads, dropout).
        hidden: ``C``.
        reasoning_steps: ``S``, tokens per reasoning sequence (``H_plan + 1`` for QIRL, 1 for C.A., 0 for none).
        num_queries: ``L`` learnable queries when ``reasoning_steps == 0``.
        has_positions: Whether the reasoning comes with positions (QIRL's GRTs).
    """

    def __init__(
        self,
        decoder: DecoderConfig,
        encoder: EncoderConfig,
        hidden: int,
        *,
        reasoning_steps: int,
        num_queries: int,
        has_positions: bool = False,
    ) -> None:
        super().__init__()
        self.future_steps = decoder.future_steps
        self.output_scale = decoder.output_scale
        self.has_reasoning = reasoning_steps > 0
        if self.has_reasoning:
            self.token_mlp = mlp(hidden, hidden, hidden)
            self.position_mlp = mlp(2, hidden, hidden) if has_positions else None
            self.fuse = mlp(hidden, hidden, hidden)
            self.step_embedding = nn.Parameter(torch.zeros(reasoning_steps, hidden))  # [S, C]
            self.read = TransformerLayer(hidden, encoder.num_heads, encoder.dropout)
            self.base_query = nn.Parameter(torch.randn(hidden) * 0.02)  # [C], shared: L varies train/eval
        else:
            self.queries = nn.Parameter(torch.randn(num_queries, hidden) * 0.02)  # [L, C]
        self.use_context = decoder.proposal_context_attention or not self.has_reasoning
        if self.use_context:
            self.context_attention = TransformerLayer(hidden, encoder.num_heads, encoder.dropout)
        self.head = mlp(hidden, 2 * hidden, 2 * decoder.future_steps)

    def embed(self, reasoning: Reasoning) -> torch.Tensor:
        """``[B, L, S, C]`` fused GRT embeddings ``fuse(MLP(token) + MLP(position)) + step embedding``."""
        if reasoning.grid_tokens is not None and reasoning.index is not None and self.position_mlp is not None:
            b, cells, c = reasoning.grid_tokens.shape
            pos = reasoning.cell_positions.to(reasoning.grid_tokens.dtype) / POSITION_SCALE  # [H*W, 2]
            per_cell = self.fuse(self.token_mlp(reasoning.grid_tokens) + self.position_mlp(pos))  # [B, H*W, C]
            _, n, s = reasoning.index.shape
            flat = reasoning.index.reshape(b, n * s)  # [B, L*S]
            e = per_cell.gather(1, flat[..., None].expand(-1, -1, c)).view(b, n, s, c)  # [B, L, S, C]
        else:
            e = self.token_mlp(reasoning.sequence_tokens())  # [B, L, S, C]
            if reasoning.positions is not None and self.position_mlp is not None:
                e = e + self.position_mlp(reasoning.positions / POSITION_SCALE)  # [B, L, S, C]
            e = self.fuse(e)  # [B, L, S, C]
        return e + self.step_embedding[: e.shape[2]]  # [B, L, S, C]

    def forward(self, context: Context, reasoning: Reasoning | None) -> Proposals:
        """Regress proposals.

        Args:
            context: Encoded scene.
            reasoning: Reasoning tokens ``[B, L, S, C]`` (+ positions), or None (``reasoner="none"``).

        Returns:
            :class:`Proposals` with ``L`` trajectories.
        """
        b = context.tokens.shape[0]
        fused = None
        if reasoning is not None and self.has_reasoning:
            fused = self.embed(reasoning)  # [B, L, S, C]
            query = fused.amax(dim=2) + self.base_query  # [B, L, C]
        else:
            query = self.queries[None].expand(b, -1, -1)  # [B, L, C]
        n, c = query.shape[1], query.shape[2]
        if self.use_context:
            query = self.context_attention(
                query, context.tokens, key_valid=context.valid, memory_pos=context.pos_embedding
            )  # [B, L, C]
        if fused is not None:
            s = fused.shape[2]
            query = self.read(query.reshape(b * n, 1, c), fused.reshape(b * n, s, c)).view(b, n, c)  # [B, L, C]
        trajectories = self.head(query).view(b, n, self.future_steps, 2) * self.output_scale  # [B, L, Tf, 2]
        return Proposals(trajectories=trajectories, features=query)
