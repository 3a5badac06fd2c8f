"""MaxEnt IRL learners on grid MDPs: linear (Ziebart et al. 2008); the deep one is :mod:`fim_irl.deep_maxent`.

Both fit a reward to demonstrations: scene ``n`` has per-cell features ``features[n] [F, H, W]``, a start cell
and a demo path (conventions of :func:`fim_irl.prepare_demo`). Several demos of one scene are passed as several
rows (``features.expand`` costs no memory).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Literal, NamedTuple

import torch
from torch import nn

from ._checks import check_horizon, check_start, check_valid
from .loss import DemoPath, maxent_nll, prepare_demo
from .moves import MOVES_8
from .soft_vi import soft_value_iteration, visitation_frequency

__all__ = ["LinearMaxEntResult", "feature_counts", "fit_linear_maxent"]

Objective = Callable[[torch.Tensor, torch.Tensor | None], tuple[float, torch.Tensor, torch.Tensor]]
"""A linear learner's objective: ``(theta [F], demo rows [b] or None: all)`` to the mean NLL of those demos and
their mean expected and empirical feature counts ``[F]`` (the NLL's gradient is their difference)."""


def feature_counts(features: torch.Tensor, *, visitation: torch.Tensor) -> torch.Tensor:
    """Feature counts ``sum_s visitation[b, s] * features[b, :, s]``.

    Args:
        features: ``[B, F, H, W]`` per-cell features.
        visitation: ``[B, H, W]`` visitation (expected SVF or demo counts).

    Returns:
        ``[B, F]``.
    """
    if features.ndim != 4 or visitation.ndim != 3 or features.shape[:1] + features.shape[2:] != visitation.shape:
        raise ValueError(
            f"features must be [B, F, H, W] and visitation [B, H, W] with matching B, H, W; got "
            f"{tuple(features.shape)} and {tuple(visitation.shape)}"
        )
    return torch.einsum("bfhw,bhw->bf", features, visitation.to(features.dtype))


@dataclass
class LinearMaxEntResult:
    """Result of :func:`fit_linear_maxent`.

    Attributes:
        weights: ``[F]`` learned ``theta`` (reward = ``features . theta``).
        history: Mean negative log-likelihood per demo before each update.
        grad_norm: ``||expected - empirical feature counts||`` before each update.
        expected_counts: ``[F]`` mean expected feature counts of the final weights (over all demos).
        empirical_counts: ``[F]`` mean feature counts of the demos.
        steps: Number of updates taken.
        converged: True if the gradient norm fell below ``tol``.
    """

    weights: torch.Tensor
    history: list[float] = field(default_factory=list)
    grad_norm: list[float] = field(default_factory=list)
    expected_counts: torch.Tensor | None = None
    empirical_counts: torch.Tensor | None = None
    steps: int = 0
    converged: bool = False

    def reward(self, features: torch.Tensor) -> torch.Tensor:
        """``[B, H, W]`` reward of ``features [B, F, H, W]`` under the learned weights."""
        return torch.einsum("bfhw,f->bhw", features, self.weights.to(features.dtype))


def _check_features(features: object, layout: str) -> None:
    """Raise unless ``features`` is a float32/float64 tensor with 4 dimensions (``layout`` names them)."""
    if (
        not isinstance(features, torch.Tensor)
        or features.ndim != 4
        or features.dtype not in (torch.float32, torch.float64)
    ):
        got = tuple(features.shape) if isinstance(features, torch.Tensor) else type(features).__name__
        raise ValueError(f"features must be a float tensor {layout}, got {got}")


class _Demos(NamedTuple):
    """A learner's checked inputs: ``S`` scenes and the ``N`` demos on them (``S = N`` without ``scene_index``).

    Attributes:
        features: ``[S, F, H, W]`` per-cell features.
        horizon: ``T``.
        valid: ``[S, H, W]`` bool enterable cells, or None (all).
        start: ``[S, 2]`` long start cells.
        moves: The move set.
        demo: The ``N`` demos (:class:`fim_irl.DemoPath`, counts in the features' dtype).
        scene: ``[N]`` long scene of each demo, or None: demo ``n`` is on scene ``n``.
    """

    features: torch.Tensor
    horizon: int
    valid: torch.Tensor | None
    start: torch.Tensor
    moves: Sequence[Sequence[int]] | torch.Tensor
    demo: DemoPath
    scene: torch.Tensor | None


def _check_demos(
    features: torch.Tensor,
    demo_path: torch.Tensor,
    start: torch.Tensor,
    horizon: int,
    valid: torch.Tensor | None,
    demo_length: torch.Tensor | None,
    moves: Sequence[Sequence[int]] | torch.Tensor,
    scene_index: torch.Tensor | None = None,
) -> _Demos:
    """Check a learner's inputs (see :func:`fit_linear_maxent`) and prepare its demos."""
    _check_features(features, "[N, F, H, W]" if scene_index is None else "[S, F, H, W]")
    S, _, H, W = features.shape
    T = check_horizon(horizon)
    vmask = check_valid(valid, (S, H, W))
    st = check_start(start, S, H, W, vmask, features.device)
    si = None
    if scene_index is not None:
        si = torch.as_tensor(scene_index, device=features.device)
        if si.ndim != 1 or si.is_floating_point() or si.numel() < 1:
            raise ValueError(f"scene_index must be a 1-D integer tensor [N], got {tuple(si.shape)}")
        si = si.long()
        if bool((si < 0).any()) or bool((si >= S).any()):
            raise ValueError(f"scene_index must lie in [0, {S}), got values in [{int(si.min())}, {int(si.max())}]")
    demo = prepare_demo(
        demo_path,
        start=st if si is None else st[si],
        horizon=T,
        shape=(S if si is None else si.numel(), H, W),
        valid=vmask if si is None or vmask is None else vmask[si],
        demo_length=demo_length,
        moves=moves,
        dtype=features.dtype,
    )
    return _Demos(features, T, vmask, st, moves, demo, si)


def fit_linear_maxent(
    features: torch.Tensor,
    *,
    demo_path: torch.Tensor,
    start: torch.Tensor,
    horizon: int,
    valid: torch.Tensor | None = None,
    demo_length: torch.Tensor | None = None,
    moves: Sequence[Sequence[int]] | torch.Tensor = MOVES_8,
    steps: int = 200,
    lr: float = 0.1,
    optimizer: Literal["adam", "sgd"] = "adam",
    l2: float = 0.0,
    init: torch.Tensor | None = None,
    batch_size: int | None = None,
    generator: torch.Generator | None = None,
    tol: float = 0.0,
    scene_index: torch.Tensor | None = None,
    callback: Callable[[int, torch.Tensor, float], None] | None = None,
) -> LinearMaxEntResult:
    """Linear MaxEnt IRL: ``R_n = features_n . theta``, gradient = expected - empirical feature counts.

    Minimises the mean NLL (:func:`fim_irl.maxent_nll`) of the demos (plus ``l2/2 ||theta||^2``); ``history``
    holds it before each update. Each update solves soft VI on the current reward, computes the expected SVF
    from each demo's start, and steps ``theta`` along ``mean_n (phi_n . SVF_n - phi_n . demo_n) + l2 theta``
    with Adam or plain gradient descent.

    Args:
        features: ``[N, F, H, W]`` float per-cell features of the ``N`` demos' scenes.
        demo_path: ``[N, Ld, 2]`` demo cells (see :func:`fim_irl.prepare_demo`).
        start: ``[N, 2]`` long start cells.
        horizon: ``T >= 1``.
        valid: Optional ``[N, H, W]`` bool mask.
        demo_length: Optional ``[N]`` demo lengths.
        moves: Move set.
        steps: Number of updates.
        lr: Learning rate.
        optimizer: ``"adam"`` or ``"sgd"`` (gradient descent).
        l2: L2 penalty on ``theta``.
        init: ``[F]`` initial weights (default zeros).
        batch_size: Demos per update (None: all, deterministic full-batch gradient).
        generator: ``torch.Generator`` for mini-batch shuffling.
        tol: Stop when the full-batch gradient norm is below ``tol`` (checked with ``batch_size=None`` only).
        scene_index: Optional ``[N]`` long: demo ``n`` belongs to scene ``scene_index[n]``; then ``features``,
            ``start`` and ``valid`` are per *scene* (``[S, ...]``) and each update solves the ``S`` scenes once
            (many demos per scene cost no extra solves). ``batch_size`` is then ignored (always all demos).
        callback: Called as ``callback(step, theta, loss)`` after each update.

    Returns:
        :class:`LinearMaxEntResult`.

    Raises:
        ValueError: On bad inputs (see :func:`fim_irl.maxent_irl_loss`) or a bad ``optimizer``.
    """
    if optimizer not in ("adam", "sgd"):
        raise ValueError(f"optimizer must be 'adam' or 'sgd', got {optimizer!r}")
    demos = _check_demos(features, demo_path, start, horizon, valid, demo_length, moves, scene_index)
    if scene_index is None:
        objective = _per_demo_objective(demos)
    else:
        objective = _per_scene_objective(demos)
        batch_size = None  # a grouped fit always takes the full batch
    return _descend(
        objective,
        num_demos=features.shape[0],
        init=init,
        like=features,
        steps=steps,
        lr=lr,
        optimizer=optimizer,
        l2=l2,
        tol=tol,
        batch_size=batch_size,
        generator=generator,
        callback=callback,
    )


def _per_demo_objective(d: _Demos) -> Objective:
    """The objective of demos on their own scene rows (``S = N``): one solve per demo, mini-batches of rows."""
    emp_all = feature_counts(d.features, visitation=d.demo.counts)  # [N, F]

    def evaluate(theta: torch.Tensor, idx: torch.Tensor | None) -> tuple[float, torch.Tensor, torch.Tensor]:
        f, v, s, counts, emp = (
            x if idx is None or x is None else x[idx] for x in (d.features, d.valid, d.start, d.demo.counts, emp_all)
        )
        with torch.no_grad():
            r = torch.einsum("bfhw,f->bhw", f, theta)  # [b, H, W]
            res = soft_value_iteration(r, horizon=d.horizon, valid=v, moves=d.moves, start=s)
            exp_c = feature_counts(f, visitation=visitation_frequency(res))  # [b, F]
            loss = maxent_nll(r, solved=res, counts=counts).mean()
        return float(loss), exp_c.mean(0), emp.mean(0)

    return evaluate


def _per_scene_objective(d: _Demos) -> Objective:
    """The objective of demos grouped by scene (``d.scene``): one solve per scene, always the full batch.

    Scene ``s`` with ``n_s`` of the ``N`` demos enters with weight ``n_s / N`` and its demos' mean counts, so the
    objective is the mean over demos, as for :func:`_per_demo_objective`; ``idx`` is always None (no batches).
    """
    S, _, H, W = d.features.shape
    N = d.demo.counts.shape[0]
    per_scene = torch.bincount(d.scene, minlength=S).to(d.features.dtype)  # [S] demos per scene
    weight = per_scene / N  # [S]
    emp_counts = torch.zeros((S, H, W), dtype=d.features.dtype, device=d.features.device)
    emp_counts.index_add_(0, d.scene, d.demo.counts)  # [S, H, W] summed demo counts
    emp = feature_counts(d.features, visitation=emp_counts).sum(0) / N  # [F]
    mean_counts = emp_counts / per_scene.clamp(min=1)[:, None, None]  # [S, H, W]; 0 for scenes without demos

    def evaluate(theta: torch.Tensor, idx: torch.Tensor | None) -> tuple[float, torch.Tensor, torch.Tensor]:
        with torch.no_grad():
            r = torch.einsum("bfhw,f->bhw", d.features, theta)  # [S, H, W]
            res = soft_value_iteration(r, horizon=d.horizon, valid=d.valid, moves=d.moves, start=d.start)
            exp_c = (feature_counts(d.features, visitation=visitation_frequency(res)) * weight[:, None]).sum(0)
            loss = (maxent_nll(r, solved=res, counts=mean_counts) * weight).sum()
        return float(loss), exp_c, emp

    return evaluate


def _descend(
    objective: Objective,
    *,
    num_demos: int,
    init: torch.Tensor | None,
    like: torch.Tensor,
    steps: int,
    lr: float,
    optimizer: str,
    l2: float,
    tol: float,
    batch_size: int | None,
    generator: torch.Generator | None,
    callback: Callable[[int, torch.Tensor, float], None] | None,
) -> LinearMaxEntResult:
    """Fit ``theta`` (dtype and device of ``like``) on an objective: :func:`fit_linear_maxent`'s loop."""
    F = like.shape[1]
    theta = torch.zeros(F, dtype=like.dtype) if init is None else init.detach().clone().to(like.dtype)
    if theta.shape != (F,):
        raise ValueError(f"init must have shape [{F}], got {tuple(theta.shape)}")
    theta = nn.Parameter(theta.to(like.device))
    opt = torch.optim.Adam([theta], lr=lr) if optimizer == "adam" else torch.optim.SGD([theta], lr=lr)
    result = LinearMaxEntResult(weights=theta.detach())
    for k in range(steps):
        idx = None
        if batch_size is not None and batch_size < num_demos:
            idx = torch.randperm(num_demos, generator=generator)[:batch_size].to(like.device)
        loss, exp_c, emp = objective(theta, idx)
        grad = exp_c - emp + l2 * theta.detach()  # [F] the gradient of the mean NLL + l2/2 ||theta||^2
        gn = float(grad.norm())
        result.history.append(loss)
        result.grad_norm.append(gn)
        if idx is None and gn < tol:
            result.converged = True
            break
        opt.zero_grad(set_to_none=False)
        theta.grad = grad.clone()
        opt.step()
        result.steps = k + 1
        if callback is not None:
            callback(k, theta.detach(), loss)
    _, exp_c, emp = objective(theta, None)
    result.weights = theta.detach().clone()
    result.expected_counts = exp_c
    result.empirical_counts = emp
    return result
