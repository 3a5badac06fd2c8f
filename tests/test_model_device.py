"""The forward pass and the loss make every tensor on their input's device, and a collated batch is checked on the host.

A tensor made without ``device=`` inside ``forward`` or the loss lands on the CPU. On a CPU-only machine that is the
input's device, so every other test passes; on a GPU the step then fails (a CPU tensor beside CUDA ones) or waits
for the GPU (a copy from the host synchronises the stream). :class:`HostFactories` finds such calls on the CPU: a
``TorchFunctionMode`` sees every torch function call, and one that returns a tensor while taking no tensor (a
factory: ``zeros``, ``ones``, ``empty``, ``full``, ``arange``, ``tensor``, ``rand*``, ``linspace``, ``eye``,
``as_tensor`` of a list, ...) is recorded unless it names its device. ``torch.Generator`` is no torch function, so it
is replaced for the while by a constructor that records a call without ``device``. Functions that bypass torch's
function dispatch (``torch.from_numpy``) are not seen; ``fim_predictor.baselines.lane_anchors`` uses it on purpose
(a host-side lane search whose result is moved to the batch's device).
"""

from __future__ import annotations

import dataclasses
import pickle
import traceback
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
import torch
from test_model_support import one_torch_thread, tiny_batch, tiny_config, tiny_decoder  # noqa: F401 (autouse)
from torch.overrides import TorchFunctionMode
from torch.utils._pytree import tree_flatten

from fim_predictor.data.dataset import BatchChecks, batch_checks
from fim_predictor.model.config import FiMConfig
from fim_predictor.model.fim import FiMModel, check_batch

_TORCH_DIR = str(Path(torch.__file__).parent)
_ME = str(Path(__file__).resolve())


def _caller() -> str:
    """``file:line code`` of the innermost frame outside torch and this module's recorders."""
    for frame in reversed(traceback.extract_stack()):
        if frame.filename.startswith(_TORCH_DIR):
            continue
        if frame.filename == _ME and frame.name in {"_caller", "__torch_function__", "__new__"}:
            continue
        return f"{frame.filename}:{frame.lineno} {frame.line}"
    return "?"


class HostFactories(TorchFunctionMode):
    """Records the calls that make a tensor from no tensor without ``device=`` (and ``torch.Generator()``)."""

    def __init__(self) -> None:
        super().__init__()
        self.calls: list[str] = []

    def __torch_function__(self, func: Callable, types: Any, args: tuple = (), kwargs: dict | None = None) -> Any:
        kwargs = kwargs or {}
        out = func(*args, **kwargs)
        takes_tensor = any(isinstance(x, torch.Tensor) for x in tree_flatten((args, kwargs))[0])
        makes_tensor = any(isinstance(x, torch.Tensor) for x in tree_flatten(out)[0])
        if makes_tensor and not takes_tensor and kwargs.get("device") is None:
            self.calls.append(f"torch.{getattr(func, '__name__', func)} without device= at {_caller()}")
        return out


@contextmanager
def host_factories() -> Iterator[HostFactories]:
    """A :class:`HostFactories` mode, with ``torch.Generator`` recording its calls without a device."""
    real = torch.Generator
    mode = HostFactories()

    class RecordingGenerator(real):  # type: ignore[misc, valid-type]
        def __new__(cls, device: Any = None) -> torch.Generator:
            if device is None:
                mode.calls.append(f"torch.Generator() without device= at {_caller()}")
            return real() if device is None else real(device=device)

    torch.Generator = RecordingGenerator  # type: ignore[misc]
    try:
        with mode:
            yield mode
    finally:
        torch.Generator = real  # type: ignore[misc]


def forward_and_loss(config: FiMConfig) -> list[str]:
    """The host factory calls of a training step (forward with the trainer's generator, loss, backward) and of an
    evaluation forward (the model's own eval generator)."""
    torch.manual_seed(0)
    model = FiMModel(config)
    batch = tiny_batch(config)
    device = batch.agent_features.device
    with host_factories() as mode:
        model.train()
        out = model(batch, generator=torch.Generator(device=device).manual_seed(0))
        model.loss(batch, out).total.backward()
        model.train()
        out = model(batch)  # training without a generator: torch's global one
        model.loss(batch, out).total.backward()
        model.eval()
        with torch.no_grad():
            model(batch)
    return mode.calls


CONFIGS: dict[str, Callable[[], FiMConfig]] = {
    "qirl": tiny_config,
    # the converged recipe's decoder (configs/highway_broad.yaml)
    "broad": lambda: tiny_config(
        decoder=tiny_decoder(
            head="bimamba",
            anchor="blend",
            grt_query=True,
            lane_anchor=True,
            lane_scores=True,
            member_weights=True,
            fixed_mode="lane",
            token_stride=2,
        )
    ),  # fmt: skip
    "vanilla": lambda: tiny_config(reasoner="none", decoder=tiny_decoder(anchor="cv")),
    "cross_attention": lambda: tiny_config(reasoner="cross_attention", decoder=tiny_decoder(anchor="cv")),
    "nms_no_refinement": lambda: tiny_config(decoder=tiny_decoder(clustering="nms", refinement=False)),
    "mamba_fixed_cv": lambda: tiny_config(decoder=tiny_decoder(head="mamba", fixed_mode="cv", anchor="grt")),
    "no_ogm": lambda: tiny_config(use_ogm=False),
}


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_forward_and_loss_make_no_tensor_off_the_inputs_device(name: str) -> None:
    calls = forward_and_loss(CONFIGS[name]())
    assert not calls, "\n".join(calls)


INJECTIONS: dict[str, Callable[[], object]] = {
    "zeros": lambda: torch.zeros(3),
    "arange": lambda: torch.arange(4),
    "tensor": lambda: torch.tensor([1.0, 2.0]),
    "full": lambda: torch.full((2,), 1.5, dtype=torch.float64),
    "rand": lambda: torch.rand(2),
    "as_tensor of a list": lambda: torch.as_tensor([1, 2]),
    "Generator": lambda: torch.Generator().manual_seed(1),
}


@pytest.mark.parametrize("where", ["forward", "loss"])
@pytest.mark.parametrize("name", sorted(INJECTIONS))
def test_an_injected_host_tensor_is_found(monkeypatch, where: str, name: str) -> None:
    """The check fails when a factory without ``device=`` is put into the forward pass or the loss."""
    inject = INJECTIONS[name]
    if where == "forward":  # inside FiMModel.forward, as a submodule's code would run
        import fim_predictor.model.fim as fim

        real_anchors = fim.lane_anchors
        monkeypatch.setattr(fim, "lane_anchors", lambda batch, **kw: (inject(), real_anchors(batch, **kw))[1])
    else:  # inside the loss, as fim_predictor.losses code would run
        import fim_predictor.model.fim as fim

        real_loss = fim.fim_loss
        monkeypatch.setattr(fim, "fim_loss", lambda *a, **k: (inject(), real_loss(*a, **k))[1])
    calls = forward_and_loss(CONFIGS["broad"]())
    assert calls, f"{name} injected into the {where} was not found"
    assert all(__file__ in call or _ME in call for call in calls), calls  # named where it was made
    with pytest.raises(AssertionError):
        assert not calls, "\n".join(calls)


def test_the_same_calls_with_a_device_pass() -> None:
    with host_factories() as mode:
        torch.zeros(3, device="cpu")
        torch.arange(4, device=torch.device("cpu"))
        torch.Generator(device="cpu")
        torch.zeros_like(torch.ones(2, device="cpu"))  # a tensor in: its device
        torch.as_tensor(torch.ones(2, device="cpu"))
    assert not mode.calls, mode.calls


# ------------------------------------------------------------------------------- the batch checks read on the host
_READS = {"__bool__", "item", "tolist", "__int__", "__float__", "__index__", "cpu", "numpy"}


class DeviceReads(TorchFunctionMode):
    """Records the tensor methods that bring a value to the host (on a GPU: a wait for the device)."""

    def __init__(self) -> None:
        super().__init__()
        self.calls: list[str] = []

    def __torch_function__(self, func: Callable, types: Any, args: tuple = (), kwargs: dict | None = None) -> Any:
        if getattr(func, "__name__", "") in _READS:
            self.calls.append(f"{func.__name__} at {_caller()}")
        return func(*args, **(kwargs or {}))


def test_a_collated_batch_is_checked_without_reading_its_tensors() -> None:
    config = tiny_config()
    batch = tiny_batch(config)
    assert isinstance(batch.checks, BatchChecks) and batch.checks == batch_checks(batch)
    assert batch.checks.non_finite == () and batch.checks.target_observed
    assert batch.checks.demo_starts == (tuple(config.grid.agent_cell),)
    moved = batch.to("cpu")
    assert moved.checks is batch.checks  # kept by .to (and .pin_memory, the same code)
    assert pickle.loads(pickle.dumps(batch)).checks == batch.checks  # kept through DataLoader workers
    with DeviceReads() as reads:
        check_batch(moved, config)
    assert not reads.calls, reads.calls
    rebuilt = dataclasses.replace(batch)
    assert rebuilt.checks is None  # made otherwise: checked by reading the tensors
    with DeviceReads() as reads:
        check_batch(rebuilt, config)
    assert reads.calls


@pytest.mark.parametrize("field", ["agent_features", "future", "origin"])
def test_checks_recorded_at_collation_reject_the_batch(field: str) -> None:
    """A batch collated from a bad sample is rejected by the model from the record, with the same message."""
    config = tiny_config()
    batch = tiny_batch(config, scenes=1, targets=1)
    spoiled = dataclasses.replace(batch, **{field: getattr(batch, field).clone().fill_(float("nan"))})
    spoiled.checks = batch_checks(spoiled)  # as collate_samples records it
    with DeviceReads() as reads, pytest.raises(ValueError, match=f"batch.{field} holds NaN or inf values"):
        check_batch(spoiled, config)
    assert not reads.calls
    mask = batch.agent_mask.clone()
    mask[:, 0, -1] = False
    unobserved = dataclasses.replace(batch, agent_mask=mask)
    unobserved.checks = batch_checks(unobserved)
    with pytest.raises(ValueError, match="agent 0"):
        check_batch(unobserved, config)


def test_checked_and_unchecked_batches_predict_the_same() -> None:
    config = CONFIGS["broad"]()
    torch.manual_seed(0)
    model = FiMModel(config).eval()
    batch = tiny_batch(config)
    with torch.no_grad():
        a = model(batch)
        b = model(dataclasses.replace(batch))
    assert torch.equal(a.trajectories, b.trajectories) and torch.equal(a.probabilities, b.probabilities)
