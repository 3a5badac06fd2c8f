"""The proposal decoder's deduplicated GRT read (one projection per distinct (cell, step)) against the plain path."""

from __future__ import annotations

import pytest
import torch
from test_model_support import tiny_batch, tiny_config

import fim_predictor.model.proposal_decoder as proposal_decoder
from fim_predictor.model.attention import TransformerLayer
from fim_predictor.model.context_encoder import Context
from fim_predictor.model.fim import FiMModel
from fim_predictor.model.proposal_decoder import ProposalDecoder, _distinct
from fim_predictor.model.qirl_head import Reasoning

RTOL, ATOL = 1e-5, 1e-6


@pytest.fixture(autouse=True)
def one_torch_thread():
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


def _walks(b: int, n: int, s: int, height: int, width: int, generator: torch.Generator) -> torch.Tensor:
    """``[B, L, S]`` flat cells of random 8-connected walks (with stays) from one start cell per scene."""
    cells = torch.empty(b, n, s, 2, dtype=torch.long)
    cells[:, :, 0] = torch.tensor([height // 4, width // 2])
    for t in range(1, s):
        move = torch.randint(-1, 2, (b, n, 2), generator=generator)
        cells[:, :, t] = cells[:, :, t - 1] + move
        cells[:, :, t, 0].clamp_(0, height - 1)
        cells[:, :, t, 1].clamp_(0, width - 1)
    return cells[..., 0] * width + cells[..., 1]


def _setup(
    *, b: int, n: int, s: int, height: int, width: int, hidden: int = 16, seed: int = 0, zero_steps: bool = False
):
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    module = ProposalDecoder(
        hidden, future_steps=6, num_heads=4, dropout=0.0, reasoning_steps=s, num_queries=n, has_positions=True
    )
    if not zero_steps:  # the learned step embedding starts at zero (ties in the max-pool); also test it trained
        with torch.no_grad():
            module.step_embedding.normal_(generator=gen)
    cells = height * width
    grid_tokens = torch.randn(b, cells, hidden, generator=gen, requires_grad=True)
    ij = torch.stack(torch.meshgrid(torch.arange(height), torch.arange(width), indexing="ij"), -1).reshape(cells, 2)
    index = _walks(b, n, s, height, width, gen)
    positions = ij.float()[index] * 2.0  # [B, L, S, 2]
    reasoning = Reasoning(
        tokens=None, positions=positions, grid_tokens=grid_tokens, index=index, cell_positions=ij.float() * 2.0
    )
    valid = torch.ones(b, 7, dtype=torch.bool)
    valid[0, 5:] = False
    context = Context(
        tokens=torch.randn(b, 7, hidden, generator=gen, requires_grad=True),
        valid=valid,
        poses=torch.zeros(b, 7, 3),
        pos_embedding=torch.randn(b, 7, hidden, generator=gen),
    )
    weights = torch.randn(b, n, 6, 2, generator=gen), torch.randn(b, n, hidden, generator=gen)
    return module, context, reasoning, weights


def _run(module, context, reasoning, weights, *, dedup: bool, train: bool):
    module.dedup_read = dedup
    module.train(train)
    for p in list(module.parameters()) + [reasoning.grid_tokens, context.tokens]:
        p.grad = None
    out = module(context, reasoning)
    ((out.trajectories * weights[0]).sum() + (out.features * weights[1]).sum()).backward()
    grads = {name: p.grad.clone() for name, p in module.named_parameters() if p.grad is not None}
    grads["grid_tokens"] = reasoning.grid_tokens.grad.clone()
    grads["context"] = context.tokens.grad.clone()
    return out.trajectories.detach(), out.features.detach(), grads


@pytest.mark.parametrize("train", [False, True])
@pytest.mark.parametrize(
    "shape",
    [
        dict(b=3, n=24, s=9, height=12, width=12),  # distinct pairs, presence bitmap
        dict(b=5, n=5, s=4, height=40, width=40),  # distinct pairs, torch.unique (range >> tokens)
        dict(b=3, n=40, s=5, height=3, width=3),  # dense (cell, step) table (fewer pairs than tokens)
    ],
)
@pytest.mark.parametrize("zero_steps", [False, True])
def test_dedup_read_matches_plain_path(shape, train, zero_steps, monkeypatch) -> None:
    # two scenes per chunk: several chunks, a ragged last one
    monkeypatch.setattr(proposal_decoder, "CHUNK_FLOATS", 2 * shape["n"] * shape["s"] * 2 * 16)
    module, context, reasoning, weights = _setup(**shape, zero_steps=zero_steps)
    traj0, feat0, grads0 = _run(module, context, reasoning, weights, dedup=False, train=train)
    traj1, feat1, grads1 = _run(module, context, reasoning, weights, dedup=True, train=train)
    torch.testing.assert_close(traj1, traj0, rtol=RTOL, atol=ATOL)
    torch.testing.assert_close(feat1, feat0, rtol=RTOL, atol=ATOL)
    names = {name for name, _ in module.named_parameters()}
    assert set(grads0) == set(grads1) == names | {"grid_tokens", "context"}  # every parameter gets a gradient
    for name, g in grads0.items():
        torch.testing.assert_close(grads1[name], g, rtol=RTOL, atol=1e-5, msg=name)
        assert g.abs().sum() > 0 or name == "context", name


def test_dedup_read_one_chunk_and_many(monkeypatch) -> None:
    module, context, reasoning, weights = _setup(b=4, n=16, s=7, height=10, width=10)
    results = []
    for floats in (1, 10**9):  # one scene per chunk / all scenes in one chunk (as off the CPU)
        monkeypatch.setattr(proposal_decoder, "CHUNK_FLOATS", floats)
        results.append(_run(module, context, reasoning, weights, dedup=True, train=False))
    plain = _run(module, context, reasoning, weights, dedup=False, train=False)
    for traj, feat, _ in results:
        torch.testing.assert_close(traj, plain[0], rtol=RTOL, atol=ATOL)
        torch.testing.assert_close(feat, plain[1], rtol=RTOL, atol=ATOL)


def test_dedup_read_skipped_without_grid_index() -> None:
    module, context, reasoning, weights = _setup(b=2, n=6, s=5, height=6, width=6)
    tokens = reasoning.sequence_tokens().detach()
    explicit = Reasoning(tokens=tokens, positions=reasoning.positions)  # no grid_tokens / index: plain path only
    module.eval()
    with torch.no_grad():
        module.dedup_read = True
        a = module(context, explicit)
        module.dedup_read = False
        b = module(context, explicit)
    assert torch.equal(a.trajectories, b.trajectories)


@pytest.mark.parametrize("key_range", [50, 10_000])
def test_distinct_matches_torch_unique(key_range: int) -> None:
    keys = torch.randint(0, key_range, (300,), generator=torch.Generator().manual_seed(1))
    distinct, inverse = _distinct(keys, key_range)
    ref_distinct, ref_inverse = torch.unique(keys, sorted=True, return_inverse=True)
    assert torch.equal(distinct, ref_distinct) and torch.equal(inverse, ref_inverse)
    assert torch.equal(distinct[inverse], keys)


def test_transformer_layer_split_equals_forward() -> None:
    torch.manual_seed(0)
    layer = TransformerLayer(16, 4).eval()
    x, memory, pos = torch.randn(3, 5, 16), torch.randn(3, 7, 16), torch.randn(3, 7, 16)
    valid = torch.ones(3, 7, dtype=torch.bool)
    valid[1, 4:] = False
    full = layer(x, memory, key_valid=valid, memory_pos=pos)
    split = layer.attend_projected(x, layer.project_memory(memory, pos), key_valid=valid)
    assert torch.equal(full, split)
    assert layer.project_memory(memory, pos).shape == (3, 7, 32)
    with pytest.raises(ValueError, match="self-attention"):
        TransformerLayer(16, 4, cross=False).project_memory(memory)


@pytest.mark.parametrize("train", [False, True])
def test_full_model_same_with_and_without_dedup(train: bool) -> None:
    config = tiny_config()
    batch = tiny_batch(config)
    torch.manual_seed(0)
    model = FiMModel(config).train(train)
    results = []
    for dedup in (False, True):
        model.proposal_decoder.dedup_read = dedup
        model.zero_grad(set_to_none=True)
        out = model(batch, generator=torch.Generator().manual_seed(3))
        model.loss(batch, out).total.backward()
        grads = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
        results.append((out, grads))
    (out0, grads0), (out1, grads1) = results
    for field in ("trajectories", "probabilities", "all_proposals"):
        torch.testing.assert_close(getattr(out1, field), getattr(out0, field), rtol=RTOL, atol=ATOL, msg=field)
    assert set(grads0) == set(grads1)
    assert any(n.startswith("proposal_decoder.read.norm_kv") for n in grads1)
    for name, g in grads0.items():
        torch.testing.assert_close(grads1[name], g, rtol=RTOL, atol=1e-5, msg=name)
