"""Mamba layers and the selective scan: shapes, fast scan vs the step-by-step reference, equality with mambapy
under copied weights, the bidirectional construction, causality, determinism and config validation."""

from __future__ import annotations

import copy

import pytest
import torch
import torch.nn.functional as F

from fim_predictor.model import (
    SCAN_METHODS,
    Mamba,
    MambaBlock,
    MambaConfig,
    MambaMixer,
    load_mambapy_state_dict,
    selective_scan,
    selective_scan_reference,
)


def scan_inputs(Bn, L, ED, N, dtype=torch.float64, seed=0, requires_grad=True):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(Bn, L, ED, generator=g, dtype=dtype)
    delta = F.softplus(torch.randn(Bn, L, ED, generator=g, dtype=dtype) - 1.0)
    A = -torch.exp(torch.randn(ED, N, generator=g, dtype=dtype))
    B = torch.randn(Bn, L, N, generator=g, dtype=dtype)
    C = torch.randn(Bn, L, N, generator=g, dtype=dtype)
    D = torch.randn(ED, generator=g, dtype=dtype)
    return [t.requires_grad_(requires_grad) for t in (x, delta, A, B, C, D)]


# ---------------------------------------------------------------------------------------------------------------
# selective scan
# ---------------------------------------------------------------------------------------------------------------
FLOAT64_METHODS = tuple(m for m in SCAN_METHODS if m != "native")  # the C scan takes float32 only


def test_scan_methods_documented():
    assert SCAN_METHODS == ("auto", "native", "chunked", "sequential")


def test_reference_matches_closed_form_single_channel():
    # one sequence, one channel, one state: h_t = a_t h_{t-1} + d_t b_t x_t written out by hand
    x = torch.tensor([[[1.0], [2.0], [-1.0]]], dtype=torch.float64)
    delta = torch.tensor([[[0.5], [0.1], [1.0]]], dtype=torch.float64)
    A = torch.tensor([[-2.0]], dtype=torch.float64)
    B = torch.tensor([[[1.0], [3.0], [0.5]]], dtype=torch.float64)
    C = torch.tensor([[[2.0], [1.0], [-1.0]]], dtype=torch.float64)
    D = torch.tensor([0.25], dtype=torch.float64)
    h, expect = 0.0, []
    for t in range(3):
        a = torch.exp(delta[0, t, 0] * A[0, 0])
        h = a * h + delta[0, t, 0] * B[0, t, 0] * x[0, t, 0]
        expect.append(C[0, t, 0] * h + D[0] * x[0, t, 0])
    expect = torch.stack(expect).view(1, 3, 1)
    for method in FLOAT64_METHODS:
        torch.testing.assert_close(selective_scan(x, delta, A, B, C, D, method=method), expect)


@pytest.mark.parametrize("chunk_size", [None, 1, 2, 3, 64])
def test_chunked_matches_reference_values_and_gradients(chunk_size):
    ins = scan_inputs(5, 9, 6, 4, dtype=torch.float64)
    y_ref = selective_scan_reference(*ins)
    y = selective_scan(*ins, method="chunked", chunk_size=chunk_size)
    torch.testing.assert_close(y, y_ref, rtol=1e-12, atol=1e-12)
    gy = torch.randn_like(y)
    g_ref = torch.autograd.grad(y_ref, ins, gy)
    g = torch.autograd.grad(y, ins, gy)
    for name, a, b in zip("x delta A B C D".split(), g, g_ref, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10, msg=f"gradient wrt {name}")


def test_chunked_matches_reference_float32_realistic_sizes():
    ins = scan_inputs(6, 31, 32, 16, dtype=torch.float32, seed=3)
    y_ref = selective_scan_reference(*ins)
    y = selective_scan(*ins)
    torch.testing.assert_close(y, y_ref, rtol=1e-5, atol=1e-5)
    gy = torch.randn_like(y)
    for a, b in zip(torch.autograd.grad(y, ins, gy), torch.autograd.grad(y_ref, ins, gy), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("method", FLOAT64_METHODS)
def test_gradcheck_float64(method):
    ins = scan_inputs(3, 5, 3, 2, dtype=torch.float64, seed=1)
    assert torch.autograd.gradcheck(lambda *a: selective_scan(*a, method=method, chunk_size=2), ins)


def test_chunked_partial_requires_grad_and_noncontiguous_inputs():
    x, delta, A, B, C, D = scan_inputs(4, 7, 5, 3, requires_grad=False)
    x = x.transpose(1, 2).contiguous().transpose(1, 2).requires_grad_()  # non-contiguous (B, L, ED)
    BC = torch.cat([B, C], dim=-1)
    B2, C2 = BC.split(3, dim=-1)  # non-contiguous views
    y = selective_scan(x, delta, A, B2, C2, D)
    torch.testing.assert_close(y, selective_scan_reference(x, delta, A, B, C, D))
    (gx,) = torch.autograd.grad(y.sum(), [x])
    (gx_ref,) = torch.autograd.grad(selective_scan_reference(x, delta, A, B, C, D).sum(), [x])
    torch.testing.assert_close(gx, gx_ref)


def test_scan_edge_cases_and_errors():
    ins = scan_inputs(2, 0, 3, 2)
    for method in SCAN_METHODS:
        assert selective_scan(*ins, method=method).shape == (2, 0, 3)
    x, delta, A, B, C, D = scan_inputs(2, 4, 3, 2)
    with pytest.raises(ValueError, match="unknown selective scan method"):
        selective_scan(x, delta, A, B, C, D, method="pscan")
    with pytest.raises(ValueError, match="chunk_size"):
        selective_scan(x, delta, A, B, C, D, chunk_size=0)
    with pytest.raises(ValueError, match="A must be"):
        selective_scan(x, delta, A[:2], B, C, D)
    with pytest.raises(ValueError, match="B must be"):
        selective_scan(x, delta, A, B[:, :3], C, D)
    with pytest.raises(ValueError, match="delta"):
        selective_scan(x, delta[:1], A, B, C, D)


# ---------------------------------------------------------------------------------------------------------------
# modules
# ---------------------------------------------------------------------------------------------------------------
def test_config_derived_fields():
    cfg = MambaConfig(d_model=40)
    assert cfg.d_inner == 80 and cfg.dt_rank == 3 and cfg.n_layers == 4 and cfg.scan == "auto"
    assert MambaConfig(d_model=16, dt_rank=5).dt_rank == 5


@pytest.mark.parametrize(
    "kwargs",
    [
        {"d_model": 0},
        {"d_model": -3},
        {"d_model": 8, "n_layers": 0},
        {"d_model": 8, "d_state": 0},
        {"d_model": 8, "dt_rank": "big"},
        {"d_model": 8, "dt_rank": 0},
        {"d_model": 8, "dt_min": 0.5, "dt_max": 0.1},
        {"d_model": 8, "scan": "pscan"},
    ],
)
def test_config_validation(kwargs):
    with pytest.raises(ValueError):
        MambaConfig(**kwargs)


@pytest.mark.parametrize("bidirectional", [False, True])
def test_shapes(bidirectional):
    cfg = MambaConfig(d_model=16, n_layers=2, d_state=4, bidirectional=bidirectional)
    model = Mamba(cfg)
    x = torch.randn(3, 7, 16)
    assert model(x).shape == (3, 7, 16)
    assert MambaBlock(cfg)(x).shape == (3, 7, 16)
    assert MambaMixer(cfg)(x).shape == (3, 7, 16)
    assert model(torch.randn(2, 1, 16)).shape == (2, 1, 16)
    names = {n for n, _ in model.named_parameters()}
    assert ("layers.0.mixer.A_b_log" in names) == bidirectional
    with pytest.raises(ValueError, match="expects"):
        model(torch.randn(3, 7, 15))


@pytest.mark.parametrize("bidirectional", [False, True])
def test_chunked_model_matches_sequential_model(bidirectional):
    torch.manual_seed(0)
    fast = Mamba(MambaConfig(d_model=16, n_layers=2, d_state=4, bidirectional=bidirectional)).double()
    slow = copy.deepcopy(fast)
    slow.config.scan = "sequential"  # the config object is shared by the copied layers
    assert fast.config.scan == "auto"  # float64: the chunked scan
    x = torch.randn(3, 9, 16, dtype=torch.float64)
    y_fast, y_slow = fast(x), slow(x)
    torch.testing.assert_close(y_fast, y_slow, rtol=1e-12, atol=1e-12)
    y_fast.square().sum().backward()
    y_slow.square().sum().backward()
    for (name, p), q in zip(fast.named_parameters(), slow.parameters(), strict=True):
        torch.testing.assert_close(p.grad, q.grad, rtol=1e-10, atol=1e-10, msg=name)


def _mambapy_pair(dtype, pscan, d_model=24, n_layers=2, seed=0):
    mambapy = pytest.importorskip("mambapy.mamba")
    torch.manual_seed(seed)
    ref = mambapy.Mamba(mambapy.MambaConfig(d_model=d_model, n_layers=n_layers, d_state=8, pscan=pscan)).to(dtype)
    with torch.no_grad():  # move the parameters away from their structured init
        for p in ref.parameters():
            p.add_(0.05 * torch.randn_like(p))
    ours = Mamba(MambaConfig(d_model=d_model, n_layers=n_layers, d_state=8)).to(dtype)
    load_mambapy_state_dict(ours, ref)
    if dtype == torch.float64:
        # mambapy computes A = -exp(A_log.float()) and D.float() in float32 whatever the model dtype: give our
        # model that same effective A and a float32-representable D, so that float64 runs agree to rounding
        with torch.no_grad():
            for layer_ours, layer_ref in zip(ours.layers, ref.layers, strict=True):
                a32 = torch.exp(layer_ref.mixer.A_log.float()).double()
                layer_ours.mixer.A_log.copy_(torch.log(a32))
                layer_ref.mixer.D.copy_(layer_ref.mixer.D.float().double())
                layer_ours.mixer.D.copy_(layer_ref.mixer.D)
    return ours, ref


@pytest.mark.parametrize("pscan", [True, False])
@pytest.mark.parametrize("dtype, tol", [(torch.float32, 1e-5), (torch.float64, 1e-10)])
def test_equal_to_mambapy_with_copied_weights(pscan, dtype, tol):
    ours, ref = _mambapy_pair(dtype, pscan)
    x = torch.randn(4, 13, 24, dtype=dtype)
    h = x
    for layer in ours.layers:
        h = layer(h)
    y_ref = ref(x)
    torch.testing.assert_close(h, y_ref, rtol=tol, atol=tol)
    torch.testing.assert_close(ours(x), ours.norm_f(y_ref), rtol=tol, atol=tol)
    # gradients with respect to every copied parameter agree too
    h.square().mean().backward()
    y_ref.square().mean().backward()
    ref_params = dict(ref.named_parameters())
    for name, p in ours.named_parameters():
        if name.startswith("layers."):
            torch.testing.assert_close(p.grad, ref_params[name].grad, rtol=100 * tol, atol=100 * tol, msg=name)


def test_load_mambapy_state_dict_rejects_mismatch():
    mambapy = pytest.importorskip("mambapy.mamba")
    ref = mambapy.Mamba(mambapy.MambaConfig(d_model=16, n_layers=2))
    with pytest.raises(ValueError, match="unidirectional"):
        load_mambapy_state_dict(Mamba(MambaConfig(d_model=16, n_layers=2, bidirectional=True)), ref)
    with pytest.raises(ValueError, match="state dicts differ"):
        load_mambapy_state_dict(Mamba(MambaConfig(d_model=16, n_layers=3)), ref)
    with pytest.raises(ValueError, match="shape"):
        load_mambapy_state_dict(Mamba(MambaConfig(d_model=16, n_layers=2, d_state=8)), ref)


def test_bidirectional_is_forward_plus_flipped_backward_branch():
    torch.manual_seed(1)
    cfg = MambaConfig(d_model=16, d_state=4, bidirectional=True)
    bi = MambaMixer(cfg).double()
    uni_cfg = MambaConfig(d_model=16, d_state=4)
    fwd, bwd = MambaMixer(uni_cfg).double(), MambaMixer(uni_cfg).double()
    state = bi.state_dict()
    shared = {k: v for k, v in state.items() if k.startswith(("in_proj", "out_proj"))}
    fwd.load_state_dict({k: v for k, v in state.items() if k in fwd.state_dict()})
    rename = {"conv1d_b": "conv1d", "x_proj_b": "x_proj", "dt_proj_b": "dt_proj", "A_b_log": "A_log", "D_b": "D"}
    back = {}
    for k, v in state.items():
        head, _, tail = k.partition(".")
        if head in rename:
            back[rename[head] + ("." + tail if tail else "")] = v
    bwd.load_state_dict({**shared, **back})
    # the two branches have their own parameters
    assert not torch.equal(bi.A_log, bi.A_b_log) or not torch.equal(bi.x_proj.weight, bi.x_proj_b.weight)
    x = torch.randn(3, 11, 16, dtype=torch.float64)
    # out_proj has no bias (bias=False), so out_proj((y_f + y_b) * s) = out_proj(y_f * s) + out_proj(y_b * s)
    expect = fwd(x) + bwd(x.flip(1)).flip(1)
    torch.testing.assert_close(bi(x), expect, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("scan", SCAN_METHODS)
def test_unidirectional_model_is_causal_and_bidirectional_is_not(scan):
    torch.manual_seed(2)
    x = torch.randn(2, 12, 16)
    t = 5
    x2 = x.clone()
    x2[:, t + 1 :] += torch.randn(2, 12 - t - 1, 16)
    uni = Mamba(MambaConfig(d_model=16, n_layers=2, d_state=4, scan=scan))
    y, y2 = uni(x), uni(x2)
    torch.testing.assert_close(y[:, : t + 1], y2[:, : t + 1], rtol=0, atol=0)
    assert (y[:, t + 1 :] - y2[:, t + 1 :]).abs().max() > 1e-3
    bi = Mamba(MambaConfig(d_model=16, n_layers=2, d_state=4, scan=scan, bidirectional=True))
    assert (bi(x)[:, : t + 1] - bi(x2)[:, : t + 1]).abs().max() > 1e-3


def test_seeded_determinism():
    def build_and_run(seed):
        torch.manual_seed(seed)
        model = Mamba(MambaConfig(d_model=16, n_layers=2, d_state=4, bidirectional=True))
        x = torch.randn(3, 8, 16)
        y = model(x)
        y.square().mean().backward()
        return y.detach(), [p.grad.clone() for p in model.parameters()]

    y1, g1 = build_and_run(7)
    y2, g2 = build_and_run(7)
    y3, _ = build_and_run(8)
    assert torch.equal(y1, y2)
    assert all(torch.equal(a, b) for a, b in zip(g1, g2, strict=True))
    assert not torch.equal(y1, y3)


def test_initialisation_follows_mamba():
    cfg = MambaConfig(d_model=32, d_state=6, dt_min=0.01, dt_max=0.05)
    mixer = MambaMixer(cfg)
    torch.testing.assert_close(-torch.exp(mixer.A_log), -torch.arange(1.0, 7.0).repeat(64, 1))
    assert torch.equal(mixer.D, torch.ones(64))
    dt = F.softplus(mixer.dt_proj.bias)
    assert dt.min() >= 0.01 * (1 - 1e-4) and dt.max() <= 0.05 * (1 + 1e-4)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    ins = scan_inputs(4, 10, 8, 4, dtype=torch.float64, requires_grad=False)
    y_cpu = selective_scan(*ins)
    y_gpu = selective_scan(*(t.cuda() for t in ins))
    torch.testing.assert_close(y_gpu.cpu(), y_cpu)
    model = Mamba(MambaConfig(d_model=16, n_layers=2, d_state=4, bidirectional=True))
    x = torch.randn(2, 9, 16)
    y = model(x)
    torch.testing.assert_close(model.cuda()(x.cuda()).cpu(), y, rtol=1e-4, atol=1e-4)
