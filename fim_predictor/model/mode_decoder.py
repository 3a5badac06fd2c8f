"""Mode decoder: (Bi-)Mamba or MLP per mode, mode self-attention, offset and logit heads.

Mode decoder: per mode a (Bi-)Mamba or MLP over the trajectory queries -> mode token; optional mode
self-attention; heads for offsets and mode logits.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn
from torch.profiler import record_function

from fim_predictor.model.attention import TransformerLayer, mlp
from fim_predictor.model.config import Head


@dataclass
class ModeOutput:
    """Mode decoder output.

    Attributes:
        offsets: ``[B, K, Tf, 2]`` metres added to the (detached) proposals.
        logits: ``[B, K]`` mode logits.
    """

    offsets: torch.Tensor
    logits: torch.Tensor


class ScoreHead(nn.Module):
    """Mode logits from mode features and the cluster sizes.

    Plain (``relative=False``, checkpoints before ``decoder.relative_scores``): ``MLP([feature, size / L])``.

    Relative: ``MLP([feature - mean_K feature, feature, size / L]) + w log(size / L)`` with a learned ``w``
    (starting at 1). Mode features share a large common part (their spread across modes was 0.12 of a mean
    magnitude of 1.06 in a quickstart run), which the MLP's LayerNorm keeps; logits then differed by 0.04 and the
    probabilities stayed uniform (brier_6 0.694) while the modes were 4-5 m apart. The centred copy puts the
    differences first; the size prior starts the probabilities at the share of GRTs in each cluster (the GRTs are
    samples of the MaxEnt policy, so that share is its estimate of the mode's probability) instead of at uniform.

    Lane term (``lane_features > 0``, ``decoder.lane_scores``): ``+ MLP(lane relation)``, a second small MLP of
    where the mode ends relative to the target's lane (:func:`~fim_predictor.model.lane_scores.lane_relation`),
    kept apart from the feature MLP so that its few inputs are not drowned by the ``2C`` feature inputs.

    Args:
        hidden: ``C``.
        relative: Use the relative form.
        lane_features: ``G`` inputs of the lane term (0: none).
    """

    def __init__(self, hidden: int, relative: bool = False, lane_features: int = 0) -> None:
        super().__init__()
        self.relative = relative
        self.net = mlp(2 * hidden + 1 if relative else hidden + 1, hidden, 1)
        self.prior_weight = nn.Parameter(torch.ones(())) if relative else None
        self.lane_net = mlp(lane_features, hidden, 1) if lane_features > 0 else None

    def forward(
        self, features: torch.Tensor, size_fraction: torch.Tensor, lane: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``[B, K, C]``, ``[B, K]`` (and ``[B, K, G]`` with the lane term) -> ``[B, K]`` logits."""
        if (lane is None) != (self.lane_net is None):
            raise ValueError("the lane relation is needed exactly when the head has a lane term (decoder.lane_scores)")
        fraction = size_fraction[..., None].to(features.dtype)  # [B, K, 1]
        if not self.relative:
            logits = self.net(torch.cat([features, fraction], dim=-1))[..., 0]  # [B, K]
        else:
            centred = features - features.mean(dim=1, keepdim=True)  # [B, K, C]
            logits = self.net(torch.cat([centred, features, fraction], dim=-1))[..., 0]  # [B, K]
            prior = torch.log(size_fraction.to(features.dtype).clamp(min=1e-3))  # [B, K] empty clusters stay finite
            logits = logits + self.prior_weight * prior  # [B, K]
        if self.lane_net is not None:
            logits = logits + self.lane_net(lane.to(features.dtype))[..., 0]  # [B, K]
        return logits


class ModeDecoder(nn.Module):
    """Turns trajectory queries ``Q_T [B, K, Tf, C]`` into offsets and logits.

    Heads:
        ``"bimamba"``: per mode, a bidirectional (Vision-Mamba style) Mamba over ``[CLS1, Q_T, CLS2]``; the
        mode token is ``out[CLS1] + out[CLS2]``, the step tokens ``out[1:-1]``.
        ``"mamba"``: a unidirectional Mamba over ``[Q_T, CLS]``; the mode token is the CLS output (it has seen
        every step), the step tokens ``out[:-1]``.
        ``"mlp"``: step tokens ``MLP(Q_T)``, mode token ``MLP(max over steps)``.

    Then optional self-attention over the ``K`` mode tokens, ``dY = MLP(step token + mode token)`` and the
    logits from :class:`ScoreHead`.

    Args:
        hidden: ``C``.
        head: ``"bimamba"``, ``"mamba"`` or ``"mlp"``.
        mamba_layers: Mamba depth (ignored by ``"mlp"``).
        mamba_state: Mamba ``d_state`` (ignored by ``"mlp"``).
        mode_self_attention: Self-attention over the ``K`` mode tokens.
        token_stride: ``r``, future steps per query token (each regresses ``r`` offsets).
        relative_scores: The relative form of :class:`ScoreHead`.
        lane_features: ``G`` inputs of the score head's lane term (0: none).
        num_heads: Heads of the mode self-attention.
        dropout: Dropout of the mode self-attention.
    """

    def __init__(
        self,
        hidden: int,
        *,
        head: Head,
        mamba_layers: int,
        mamba_state: int,
        mode_self_attention: bool,
        token_stride: int,
        relative_scores: bool,
        num_heads: int,
        lane_features: int = 0,
        dropout: float,
    ) -> None:
        super().__init__()
        self.head = head
        if self.head in ("mamba", "bimamba"):
            from fim_predictor.model.mamba import Mamba, MambaConfig

            self.mamba = Mamba(
                MambaConfig(
                    d_model=hidden,
                    n_layers=mamba_layers,
                    d_state=mamba_state,
                    bidirectional=self.head == "bimamba",
                )
            )
            num_cls = 2 if self.head == "bimamba" else 1
            self.cls = nn.Parameter(torch.empty(num_cls, hidden))  # [n_cls, C]
            nn.init.trunc_normal_(self.cls, std=0.02)  # Vim's CLS initialisation
        else:
            self.step_mlp = mlp(hidden, hidden, hidden)
            self.pool_mlp = mlp(hidden, hidden, hidden)
        self.mode_attention = TransformerLayer(hidden, num_heads, dropout, cross=False) if mode_self_attention else None
        self.stride = token_stride
        self.offset_head = mlp(hidden, hidden, 2 * self.stride)
        self.score_head = ScoreHead(hidden, relative=relative_scores, lane_features=lane_features)

    def forward(
        self, queries: torch.Tensor, size_fraction: torch.Tensor, lane: torch.Tensor | None = None
    ) -> ModeOutput:
        """Decode modes.

        Args:
            queries: ``[B, K, Tf / r, C]`` trajectory queries, one per ``r = token_stride`` steps.
            size_fraction: ``[B, K]`` cluster sizes / L.
            lane: ``[B, K, G]`` lane relation of the modes (with the score head's lane term).

        Returns:
            :class:`ModeOutput`.
        """
        b, k, tf, c = queries.shape
        x = queries.reshape(b * k, tf, c)  # [B*K, Tf, C]
        if self.head == "bimamba":
            cls = self.cls[None].expand(b * k, -1, -1)  # [B*K, 2, C]
            with record_function("fim/mamba"):
                out = self.mamba(torch.cat([cls[:, :1], x, cls[:, 1:]], dim=1))  # [B*K, Tf+2, C]
            mode, steps = out[:, 0] + out[:, -1], out[:, 1:-1]  # [B*K, C], [B*K, Tf, C]
        elif self.head == "mamba":
            cls = self.cls[None].expand(b * k, -1, -1)  # [B*K, 1, C]
            with record_function("fim/mamba"):
                out = self.mamba(torch.cat([x, cls], dim=1))  # [B*K, Tf+1, C]
            mode, steps = out[:, -1], out[:, :-1]  # [B*K, C], [B*K, Tf, C]
        else:
            steps = self.step_mlp(x)  # [B*K, Tf, C]
            mode = self.pool_mlp(steps.amax(dim=1))  # [B*K, C]
        mode = mode.view(b, k, c)  # [B, K, C]
        if self.mode_attention is not None:
            mode = self.mode_attention(mode)  # [B, K, C]
        offsets = self.offset_head(steps.view(b, k, tf, c) + mode[:, :, None])  # [B, K, Tf/r, 2r]
        offsets = offsets.reshape(b, k, tf * self.stride, 2)  # [B, K, Tf, 2] each token regresses its r steps
        return ModeOutput(offsets=offsets, logits=self.score_head(mode, size_fraction, lane))  # [B, K]
