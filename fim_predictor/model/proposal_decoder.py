"""Proposal decoder: anchor-free queries regress L proposals.

Proposal decoder: anchor-free proposal queries read the reasoning tokens (and the context) and regress
``L`` trajectory proposals.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from fim_predictor.model.attention import TransformerLayer, mlp
from fim_predictor.model.context_encoder import Context
from fim_predictor.model.qirl_head import Reasoning

POSITION_SCALE = 10.0  # metres; GRT positions are divided by this before their MLP
ANCHOR_SCALE = 20.0  # metres; anchor points are divided by this before their MLP
ANCHOR_POINTS = 6  # anchor points (evenly spaced steps, the last one included) a query embeds
CHUNK_FLOATS = 2**21  # deduplicated path on the CPU: gathered keys/values per chunk of scenes (8 MB of float32)
BITMAP_RATIO = 16  # distinct keys by a presence bitmap when the key range is at most this many times the keys


def _distinct(keys: torch.Tensor, key_range: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``torch.unique(keys, sorted=True, return_inverse=True)`` for 1-D long ``keys`` in ``[0, key_range)``.

    A presence bitmap (linear in ``key_range``) when the range is small against the number of keys, else the
    sort of :func:`torch.unique`; both give the sorted distinct keys ``[U]`` and each key's position ``[N]``.
    """
    if key_range > BITMAP_RATIO * keys.numel():
        return torch.unique(keys, sorted=True, return_inverse=True)
    present = torch.zeros(key_range, dtype=torch.bool, device=keys.device)
    present[keys] = True
    distinct = present.nonzero().squeeze(1)  # [U] sorted
    position = torch.cumsum(present, 0) - 1  # [key_range] rank of each present key
    return distinct, position[keys]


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

    Deduplicated path (QIRL, ``dedup_read = True``, the default): the fused token of GRT step ``s`` is a function
    of the pair (cell, ``s``) alone, and the GRTs of one scene repeat those pairs often (all start in the same
    cell, policies concentrate). So the cell embedding is computed for the visited cells only, the fused tokens
    and the ``read`` layer's memory-side work (its LayerNorm and key/value projection,
    :meth:`TransformerLayer.project_memory`) once per distinct (scene, cell, step), and both are gathered per
    proposal (:meth:`grt_table`); the max-pool and the attention stay per proposal. The same values up to float
    rounding as the plain path, which runs when ``dedup_read = False`` or the reasoning has no grid index. On
    the CPU it runs chunk by chunk of scenes (:meth:`scene_chunk`).

    Query of proposal ``l``: with reasoning, a learnable query ``[C]`` (shared by all proposals, since ``L``
    differs between training and evaluation) plus the max-pool of its GRT's ``e``, so each query is anchored
    on nothing but its own GRT; without reasoning (``reasoner="none"``) a learnable ``[L, C]`` query. It
    cross-attends to the context (``context_attention``; always for ``none``), then to its own GRT's
    fused tokens; an MLP regresses ``[Tf, 2]`` (times ``output_scale`` metres).

    Query inputs (``query_inputs``): each query also adds ``MLP(its anchor at ANCHOR_POINTS steps / 20 m)``
    and ``MLP(target token)``, so a proposal knows the trajectory it is a residual of (its own GRT's, with
    ``decoder.anchor="grt"``) and the target's state (speed) without having to find them by attention.

    Args:
        hidden: ``C``.
        future_steps: ``Tf``, steps each proposal regresses.
        num_heads: Attention heads.
        dropout: Dropout of the attention and feed-forward blocks.
        output_scale: Metres per unit of the regression head's output.
        context_attention: Queries also cross-attend to the context (always without reasoning).
        reasoning_steps: ``S``, tokens per reasoning sequence (``H_plan + 1`` for QIRL, 1 for C.A., 0 for none).
        num_queries: ``L`` learnable queries when ``reasoning_steps == 0``.
        has_positions: Whether the reasoning comes with positions (QIRL's GRTs).
        query_inputs: Add the target-token (and, with ``has_anchor``, the anchor) embeddings to the queries.
        has_anchor: Whether the caller passes anchors (``decoder.anchor`` is not ``"none"``).
        has_path: Whether the caller passes each proposal's GRT as a timed path (``decoder.grt_query``).
    """

    def __init__(
        self,
        hidden: int,
        *,
        future_steps: int,
        num_heads: int,
        dropout: float,
        output_scale: float = 1.0,
        context_attention: bool = True,
        reasoning_steps: int,
        num_queries: int,
        has_positions: bool = False,
        query_inputs: bool = False,
        has_anchor: bool = False,
        has_path: bool = False,
    ) -> None:
        super().__init__()
        self.future_steps = future_steps
        self.output_scale = output_scale
        self.has_reasoning = reasoning_steps > 0
        # True: project the read layer's memory once per distinct (scene, cell, step) (see the class docstring);
        # False: the plain path (kept as the reference of the tests).
        self.dedup_read = True
        if self.has_reasoning:
            self.token_mlp = mlp(hidden, hidden, hidden)
            self.position_mlp = mlp(2, hidden, hidden) if has_positions else None
            self.fuse = mlp(hidden, hidden, hidden)
            self.step_embedding = nn.Parameter(torch.zeros(reasoning_steps, hidden))  # [S, C]
            self.read = TransformerLayer(hidden, num_heads, dropout)
            self.base_query = nn.Parameter(torch.randn(hidden) * 0.02)  # [C], shared: L varies train/eval
        else:
            self.queries = nn.Parameter(torch.randn(num_queries, hidden) * 0.02)  # [L, C]
        self.use_context = context_attention or not self.has_reasoning
        if self.use_context:
            self.context_attention = TransformerLayer(hidden, num_heads, dropout)
        self.head = mlp(hidden, 2 * hidden, 2 * future_steps)
        self.anchor_mlp = mlp(2 * ANCHOR_POINTS, hidden, hidden) if query_inputs and has_anchor else None
        self.target_mlp = mlp(hidden, hidden, hidden) if query_inputs else None
        self.path_mlp = mlp(2 * ANCHOR_POINTS, hidden, hidden) if query_inputs and has_path else None
        steps = torch.linspace(0, future_steps - 1, ANCHOR_POINTS).round().long()  # [P]
        self.register_buffer("anchor_steps", steps, persistent=False)

    def query_terms(
        self, context: Context, anchor: torch.Tensor | None, path: torch.Tensor | None = None
    ) -> torch.Tensor | None:
        """``[B, L or 1, C]`` what ``query_inputs`` adds to the queries, or None."""
        if self.target_mlp is None:
            return None
        extra = self.target_mlp(context.tokens[:, :1])  # [B, 1, C] agent 0 is the target
        if anchor is not None and self.anchor_mlp is not None:
            points = anchor.index_select(2, self.anchor_steps) / ANCHOR_SCALE  # [B, L, P, 2]
            extra = extra + self.anchor_mlp(points.flatten(2).to(extra.dtype))  # [B, L, C]
        if path is not None and self.path_mlp is not None:
            points = path.index_select(2, self.anchor_steps) / ANCHOR_SCALE  # [B, L, P, 2]
            extra = extra + self.path_mlp(points.flatten(2).to(extra.dtype))  # [B, L, C]
        return extra

    def embed(self, reasoning: Reasoning) -> torch.Tensor:
        """``[B, L, S, C]`` fused GRT embeddings ``fuse(MLP(token) + MLP(position)) + step embedding``."""
        per_cell = self.per_cell_embedding(reasoning)  # [B, H*W, C] or None
        if per_cell is not None:
            return self.grt_tokens(per_cell, reasoning.index)  # [B, L, S, C]
        e = self.token_mlp(reasoning.sequence_tokens())  # [B, L, S, C]
        if reasoning.positions is not None and self.position_mlp is not None:
            e = e + self.position_mlp(reasoning.positions / POSITION_SCALE)  # [B, L, S, C]
        e = self.fuse(e)  # [B, L, S, C]
        return e + self.step_embedding[: e.shape[2]]  # [B, L, S, C]

    def per_cell_embedding(self, reasoning: Reasoning) -> torch.Tensor | None:
        """``[B, H*W, C]`` ``fuse(MLP(grid token) + MLP(cell centre))`` per cell (QIRL), else None."""
        if reasoning.grid_tokens is None or reasoning.index is None or self.position_mlp is None:
            return None
        pos = reasoning.cell_positions.to(reasoning.grid_tokens.dtype) / POSITION_SCALE  # [H*W, 2]
        return self.fuse(self.token_mlp(reasoning.grid_tokens) + self.position_mlp(pos))  # [B, H*W, C]

    def grt_tokens(self, per_cell: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        """``[B, L, S, C]`` fused GRT tokens ``per_cell[index] + step embedding`` (``index [B, L, S]``)."""
        b, _, c = per_cell.shape
        _, n, s = index.shape
        flat = index.reshape(b, n * s)  # [B, L*S]
        e = per_cell.gather(1, flat[..., None].expand(-1, -1, c)).view(b, n, s, c)  # [B, L, S, C]
        return e + self.step_embedding[:s]  # [B, L, S, C]

    def grt_table(
        self, grid_tokens: torch.Tensor, position: torch.Tensor, index: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The fused GRT tokens, computed once per distinct (scene, cell, step).

        Args:
            grid_tokens: ``[B, H*W, C]``.
            position: ``[H*W, C]`` the position MLP of every cell centre.
            index: ``[B, L, S]`` long flat cell of every GRT step.

        Returns:
            ``table [U, C]`` and ``inverse [B*L*S]``: ``table[inverse]`` = ``grt_tokens(per_cell_embedding(...),
            index)`` flattened, up to float rounding.
        """
        b, cells, c = grid_tokens.shape
        _, n, s = index.shape
        scene_cell = (torch.arange(b, device=index.device)[:, None, None] * cells + index).reshape(-1)  # [B*L*S]
        visited, row = _distinct(scene_cell, b * cells)  # [V] scene * H*W + cell, [B*L*S]
        tokens = grid_tokens.reshape(b * cells, c).index_select(0, visited)  # [V, C]
        per_cell = self.fuse(self.token_mlp(tokens) + position.index_select(0, visited % cells))  # [V, C]
        step = self.step_embedding[:s]  # [S, C]
        key = (row.view(-1, s) * s + torch.arange(s, device=index.device)).reshape(-1)  # [B*L*S] visited * S + s
        v = per_cell.shape[0]
        if v * s <= key.numel():  # a dense table of every (visited cell, step) is smaller: no search
            return (per_cell[:, None, :] + step).reshape(v * s, c), key  # [V*S, C], [B*L*S]
        distinct, inverse = _distinct(key, v * s)  # [U], [B*L*S]
        cell = torch.div(distinct, s, rounding_mode="floor")  # [U] visited row
        # table[u] = per_cell[cell[u]] + step[s_u], gathered and added in one pass (the same sum)
        both = torch.stack([cell, distinct - cell * s + v], dim=1)  # [U, 2]
        return F.embedding_bag(both, torch.cat([per_cell, step]), mode="sum"), inverse  # [U, C], [B*L*S]

    def decode_deduplicated(
        self, context: Context, reasoning: Reasoning, extra: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``[B, L, C]`` the read proposal queries by the deduplicated path (see the class docstring)."""
        index = reasoning.index  # [B, L, S]
        grid_tokens = reasoning.grid_tokens  # [B, H*W, C]
        b, n, s = index.shape
        c = grid_tokens.shape[2]
        position = self.position_mlp(reasoning.cell_positions.to(grid_tokens.dtype) / POSITION_SCALE)  # [H*W, C]
        chunk = self.scene_chunk(grid_tokens, n * s)
        out = []
        for lo in range(0, b, chunk):
            hi = min(b, lo + chunk)
            table, inverse = self.grt_table(grid_tokens[lo:hi], position, index[lo:hi])  # [U, C], [b*L*S]
            query = table.index_select(0, inverse).view(hi - lo, n, s, c).amax(dim=2) + self.base_query  # [b, L, C]
            if extra is not None:
                query = query + extra[lo:hi]  # [b, L, C]
            if self.use_context:
                query = self.context_attention(
                    query,
                    context.tokens[lo:hi],
                    key_valid=context.valid[lo:hi],
                    memory_pos=context.pos_embedding[lo:hi],
                )  # [b, L, C]
            kv = self.read.project_memory(table).index_select(0, inverse).view((hi - lo) * n, s, 2 * c)  # [b*L, S, 2C]
            out.append(self.read.attend_projected(query.reshape(-1, 1, c), kv).view(hi - lo, n, c))  # [b, L, C]
        return torch.cat(out)  # [B, L, C]

    def scene_chunk(self, tensor: torch.Tensor, tokens_per_scene: int) -> int:
        """Scenes per chunk of the deduplicated path: all of them off the CPU, else :data:`CHUNK_FLOATS` worth.

        On the CPU, chunks of a few MB of gathered keys/values (``tokens * 2C`` floats) stay in cache, while one
        gather of all ``B * L * S`` tokens is bound by allocating and first touching hundreds of MB; results do
        not depend on the chunking (every step is per scene or per proposal).
        """
        if tensor.device.type != "cpu":
            return tensor.shape[0]
        return max(1, CHUNK_FLOATS // max(1, tokens_per_scene * 2 * tensor.shape[-1]))

    def forward(
        self,
        context: Context,
        reasoning: Reasoning | None,
        *,
        anchor: torch.Tensor | None = None,
        path: torch.Tensor | None = None,
    ) -> Proposals:
        """Regress proposals (offsets from ``anchor`` when the caller adds one).

        Args:
            context: Encoded scene.
            reasoning: Reasoning tokens ``[B, L, S, C]`` (+ positions), or None (``reasoner="none"``).
            anchor: ``[B, L or 1, Tf, 2]`` the anchors the proposals are residuals of, read by the query inputs.
            path: ``[B, L, Tf, 2]`` each proposal's GRT as a timed path (``decoder.grt_query``), or None.

        Returns:
            :class:`Proposals` with ``L`` trajectories.
        """
        b = context.tokens.shape[0]
        extra = self.query_terms(context, anchor, path)  # [B, L or 1, C] or None
        grid = reasoning is not None and reasoning.grid_tokens is not None and reasoning.index is not None
        if self.has_reasoning and self.dedup_read and grid and self.position_mlp is not None:
            query = self.decode_deduplicated(context, reasoning, extra)  # [B, L, C]
            n, c = query.shape[1], query.shape[2]
        else:  # the plain path
            fused = None
            if reasoning is not None and self.has_reasoning:
                fused = self.embed(reasoning)  # [B, L, S, C]
                query = fused.amax(dim=2) + self.base_query  # [B, L, C]
            else:
                query = self.queries[None].expand(b, -1, -1)  # [B, L, C]
            if extra is not None:
                query = query + extra  # [B, L, C]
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
