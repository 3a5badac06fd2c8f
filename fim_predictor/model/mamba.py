"""Mamba (selective state-space) layers in pure PyTorch, uni- or bidirectional.

The structure follows mambapy (alxndrTL/mamba.py, ``mambapy/mamba.py``, MIT) so that parameters can be copied
between the two by name (:func:`load_mambapy_state_dict`); mambapy itself is not needed here (tests and
benchmarks use it as an independent cross-check). One mixer::

    (x, z) = in_proj(u)                      # u: (B, L, D) -> x, z: (B, L, ED)
    x = SiLU(causal depthwise conv1d(x))
    (delta, B, C) = x_proj(x)                # (B, L, dt_rank), (B, L, N), (B, L, N)
    delta = softplus(dt_proj(delta))         # (B, L, ED)
    y = selective_scan(x, delta, A = -exp(A_log), B, C, D)
    out = out_proj(y * SiLU(z))              # (B, L, D)

Bidirectional (Vision Mamba, hustvl/Vim "v2"): a second branch with its own ``conv1d_b``, ``x_proj_b``,
``dt_proj_b``, ``A_b_log`` and ``D_b`` scans the time-flipped ``x``; its output is flipped back and added to the
forward branch's ``y`` before the shared gate and ``out_proj``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from .selective_scan import SCAN_METHODS, selective_scan

__all__ = [
    "Mamba",
    "MambaBlock",
    "MambaConfig",
    "MambaMixer",
    "RMSNorm",
    "load_mambapy_state_dict",
]


@dataclass
class MambaConfig:
    """Configuration of a Mamba stack.

    Attributes:
        d_model: Model width D (input and output feature size).
        n_layers: Number of residual Mamba blocks.
        d_state: State size N per channel.
        expand_factor: Inner expansion E; ``d_inner = E * D``.
        d_conv: Kernel size of the causal depthwise convolution.
        dt_rank: Rank of the delta projection; ``"auto"`` = ceil(d_model / 16).
        bidirectional: Add a second branch scanning the flipped sequence (own conv1d, x_proj, dt_proj,
            A_log, D); the outputs of both branches are summed.
        dt_min: Lower end of the log-uniform initial step size.
        dt_max: Upper end of the log-uniform initial step size.
        dt_init_floor: Floor of the initial step size.
        bias: Bias in in_proj and out_proj.
        conv_bias: Bias in the depthwise convolution.
        scan: Selective scan implementation: ``"auto"`` (the compiled C scan where it loads, else
            ``"chunked"``), ``"native"``, ``"chunked"`` (PyTorch, hand-written backward) or ``"sequential"`` (the
            step-by-step reference differentiated by autograd); see ``selective_scan``.
        rms_norm_eps: Epsilon of the RMS norms.
        d_inner: Derived, ``expand_factor * d_model``.
    """

    d_model: int
    n_layers: int = 4
    d_state: int = 16
    expand_factor: int = 2
    d_conv: int = 4
    dt_rank: int | str = "auto"
    bidirectional: bool = False
    dt_min: float = 0.001
    dt_max: float = 0.1
    dt_init_floor: float = 1e-4
    bias: bool = False
    conv_bias: bool = True
    scan: str = "auto"
    rms_norm_eps: float = 1e-5
    d_inner: int = field(init=False)

    def __post_init__(self) -> None:
        for name in ("d_model", "n_layers", "d_state", "expand_factor", "d_conv"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
                raise ValueError(f"MambaConfig.{name} must be a positive int, got {value!r}")
        if self.dt_rank == "auto":
            self.dt_rank = math.ceil(self.d_model / 16)
        if isinstance(self.dt_rank, bool) or not isinstance(self.dt_rank, int) or self.dt_rank <= 0:
            raise ValueError(f"MambaConfig.dt_rank must be 'auto' or a positive int, got {self.dt_rank!r}")
        if not 0.0 < self.dt_min <= self.dt_max:
            raise ValueError(f"MambaConfig needs 0 < dt_min <= dt_max, got {self.dt_min} and {self.dt_max}")
        if self.dt_init_floor < 0.0:
            raise ValueError(f"MambaConfig.dt_init_floor must be >= 0, got {self.dt_init_floor}")
        if self.rms_norm_eps <= 0.0:
            raise ValueError(f"MambaConfig.rms_norm_eps must be > 0, got {self.rms_norm_eps}")
        if self.scan not in SCAN_METHODS:
            raise ValueError(f"MambaConfig.scan must be one of {SCAN_METHODS}, got {self.scan!r}")
        self.d_inner = self.expand_factor * self.d_model


class RMSNorm(nn.Module):
    """Root-mean-square norm with a learnable gain: ``x / sqrt(mean(x^2) + eps) * weight``."""

    def __init__(self, d_model: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(d_model))  # weight: (D,)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Normalise the last dimension.

        Args:
            x: (..., D).

        Returns:
            (..., D).
        """
        return x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + self.eps) * self.weight  # (..., D)


def causal_depthwise_conv(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """Mamba's causal depthwise convolution as ``K`` shifted multiply-adds in the (B, L, ED) layout.

    The same values as ``conv1d(x.transpose(1, 2))[:, :, :L].transpose(1, 2)`` with the ``nn.Conv1d`` of
    :meth:`MambaMixer._make_branch` (``groups=ED``, ``padding=K-1``; its ``weight`` and ``bias`` are used as they
    are), without the two transposes. On the CPU, oneDNN's depthwise ``convolution_backward`` on these short
    sequences cost about 10 ms a call (96 x 128 x 32), the shifted products a fraction of it.

    Args:
        x: (B, L, ED).
        weight: (ED, 1, K).
        bias: (ED,) or None.

    Returns:
        (B, L, ED); ``y_t = bias + sum_k weight[:, 0, k] * x_{t - K + 1 + k}`` (zeros before the start).
    """
    length, k = x.shape[1], weight.shape[-1]
    xp = F.pad(x, (0, 0, k - 1, 0))  # xp: (B, L+K-1, ED), zeros before the start
    w = weight[:, 0, :].t()  # w: (K, ED)
    y = xp[:, k - 1 : k - 1 + length] * w[k - 1]  # y: (B, L, ED)
    for i in range(k - 1):
        y = y + xp[:, i : i + length] * w[i]  # y: (B, L, ED)
    return y if bias is None else y + bias


class MambaMixer(nn.Module):
    """The Mamba mixer (mambapy's ``MambaBlock``): (B, L, D) -> (B, L, D), without norm or residual.

    Parameter names match mambapy (``in_proj``, ``conv1d``, ``x_proj``, ``dt_proj``, ``A_log``, ``D``,
    ``out_proj``); the backward branch of a bidirectional mixer uses Vim's (``conv1d_b``, ``x_proj_b``,
    ``dt_proj_b``, ``A_b_log``, ``D_b``).
    """

    def __init__(self, config: MambaConfig) -> None:
        super().__init__()
        self.config = config
        d_inner = config.d_inner
        self.in_proj = nn.Linear(config.d_model, 2 * d_inner, bias=config.bias)
        self.conv1d, self.x_proj, self.dt_proj, self.A_log, self.D = self._make_branch(config)
        if config.bidirectional:
            self.conv1d_b, self.x_proj_b, self.dt_proj_b, self.A_b_log, self.D_b = self._make_branch(config)
        self.out_proj = nn.Linear(d_inner, config.d_model, bias=config.bias)

    @staticmethod
    def _make_branch(config: MambaConfig) -> tuple[nn.Conv1d, nn.Linear, nn.Linear, nn.Parameter, nn.Parameter]:
        """The per-direction parameters, initialised as in mambapy / the official Mamba."""
        d_inner, n, rank = config.d_inner, config.d_state, int(config.dt_rank)
        conv1d = nn.Conv1d(
            d_inner,
            d_inner,
            kernel_size=config.d_conv,
            bias=config.conv_bias,
            groups=d_inner,
            padding=config.d_conv - 1,
        )
        x_proj = nn.Linear(d_inner, rank + 2 * n, bias=False)
        dt_proj = nn.Linear(rank, d_inner, bias=True)
        dt_init_std = rank**-0.5
        nn.init.uniform_(dt_proj.weight, -dt_init_std, dt_init_std)
        log_dt = torch.rand(d_inner) * (math.log(config.dt_max) - math.log(config.dt_min)) + math.log(config.dt_min)
        dt = torch.exp(log_dt).clamp(min=config.dt_init_floor)  # dt: (ED,)
        inv_dt = dt + torch.log(-torch.expm1(-dt))  # inv_dt: (ED,), inverse softplus of dt
        with torch.no_grad():
            dt_proj.bias.copy_(inv_dt)
        A = torch.arange(1, n + 1, dtype=torch.float32).repeat(d_inner, 1)  # A: (ED, N), S4D-real
        A_log = nn.Parameter(torch.log(A))  # A_log: (ED, N)
        A_log._no_weight_decay = True
        D = nn.Parameter(torch.ones(d_inner))  # D: (ED,)
        D._no_weight_decay = True
        return conv1d, x_proj, dt_proj, A_log, D

    def _ssm_branch(
        self,
        x: torch.Tensor,
        conv1d: nn.Conv1d,
        x_proj: nn.Linear,
        dt_proj: nn.Linear,
        A_log: torch.Tensor,
        D: torch.Tensor,
    ) -> torch.Tensor:
        """Causal conv, SiLU and selective scan of one direction.

        Args:
            x: (B, L, ED), the x half of in_proj.
            conv1d: Depthwise causal convolution of this direction.
            x_proj: Projection to (delta, B, C).
            dt_proj: Projection of delta from dt_rank to ED.
            A_log: (ED, N).
            D: (ED,).

        Returns:
            y: (B, L, ED).
        """
        cfg = self.config
        x = causal_depthwise_conv(x, conv1d.weight, conv1d.bias)  # x: (B, L, ED), = conv1d(...)[..., :L]
        x = F.silu(x)  # x: (B, L, ED)
        delta_bc = x_proj(x)  # delta_bc: (B, L, dt_rank + 2N)
        sizes = [int(cfg.dt_rank), cfg.d_state, cfg.d_state]
        delta, B, C = torch.split(delta_bc, sizes, dim=-1)  # (B, L, dt_rank), (B, L, N), (B, L, N)
        delta = F.softplus(dt_proj(delta))  # delta: (B, L, ED)
        A = -torch.exp(A_log)  # A: (ED, N)
        return selective_scan(x, delta, A, B, C, D, method=cfg.scan)  # y: (B, L, ED)

    def forward(self, u: torch.Tensor) -> torch.Tensor:
        """Mix along the sequence.

        Args:
            u: (B, L, D).

        Returns:
            (B, L, D).
        """
        xz = self.in_proj(u)  # xz: (B, L, 2ED)
        x, z = xz.chunk(2, dim=-1)  # x, z: (B, L, ED)
        y = self._ssm_branch(x, self.conv1d, self.x_proj, self.dt_proj, self.A_log, self.D)  # y: (B, L, ED)
        if self.config.bidirectional:
            x_b = x.flip(1)  # x_b: (B, L, ED), time reversed
            y_b = self._ssm_branch(
                x_b, self.conv1d_b, self.x_proj_b, self.dt_proj_b, self.A_b_log, self.D_b
            )  # (B, L, ED)
            y = y + y_b.flip(1)  # y: (B, L, ED)
        return self.out_proj(y * F.silu(z))  # (B, L, D)


class MambaBlock(nn.Module):
    """One residual Mamba block: ``x + mixer(RMSNorm(x))``, (B, L, D) -> (B, L, D)."""

    def __init__(self, config: MambaConfig) -> None:
        super().__init__()
        self.mixer = MambaMixer(config)
        self.norm = RMSNorm(config.d_model, config.rms_norm_eps)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Apply the block.

        Args:
            x: (B, L, D).

        Returns:
            (B, L, D).
        """
        return x + self.mixer(self.norm(x))  # (B, L, D)


class Mamba(nn.Module):
    """A stack of ``n_layers`` :class:`MambaBlock` followed by a final RMSNorm, (B, L, D) -> (B, L, D).

    Unidirectional stacks are causal: the output at step t depends on inputs 0..t only.
    """

    def __init__(self, config: MambaConfig) -> None:
        super().__init__()
        self.config = config
        self.layers = nn.ModuleList([MambaBlock(config) for _ in range(config.n_layers)])
        self.norm_f = RMSNorm(config.d_model, config.rms_norm_eps)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Run the stack.

        Args:
            x: (B, L, D).

        Returns:
            (B, L, D).

        Raises:
            ValueError: If x is not (B, L, d_model).
        """
        if x.dim() != 3 or x.shape[-1] != self.config.d_model:
            raise ValueError(f"Mamba expects (B, L, {self.config.d_model}), got shape {tuple(x.shape)}")
        for layer in self.layers:
            x = layer(x)  # x: (B, L, D)
        return self.norm_f(x)  # (B, L, D)


def load_mambapy_state_dict(model: Mamba, mambapy_model: nn.Module) -> None:
    """Copy the parameters of a mambapy ``Mamba`` (or ``MambaLM.mamba``) into a unidirectional :class:`Mamba`.

    Parameters are matched by name (``layers.{i}.norm.weight``, ``layers.{i}.mixer.*``); ``norm_f`` has no
    counterpart in mambapy's ``Mamba`` and is left as it is (mambapy's ``MambaLM`` keeps its own ``norm_f``).

    Args:
        model: The destination; must be unidirectional with the same sizes.
        mambapy_model: A ``mambapy.mamba.Mamba`` (duck-typed: anything with the same state-dict names).

    Raises:
        ValueError: If the model is bidirectional, or names or shapes do not match.
    """
    if model.config.bidirectional:
        raise ValueError("mambapy's Mamba is unidirectional; build the destination with bidirectional=False")
    source = mambapy_model.state_dict()
    target = model.state_dict()
    wanted = {k for k in target if k.startswith("layers.")}
    missing = sorted(wanted - source.keys())
    unexpected = sorted(source.keys() - wanted)
    if missing or unexpected:
        raise ValueError(f"state dicts differ: missing {missing[:5]}, unexpected {unexpected[:5]}")
    for key in wanted:
        if source[key].shape != target[key].shape:
            raise ValueError(f"{key}: shape {tuple(source[key].shape)} != {tuple(target[key].shape)}")
    model.load_state_dict({k: source[k] for k in wanted}, strict=False)
