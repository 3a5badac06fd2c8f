"""The compiled C selective scan: equal to the float64 reference in values and gradients, thread-count independent,
used by ``method="auto"`` and under bf16 autocast, and a clean fallback where it cannot be built."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest
import torch

from fim_predictor.model import native_scan
from fim_predictor.model.mamba import Mamba, MambaConfig
from fim_predictor.model.selective_scan import selective_scan, selective_scan_reference

pytestmark = pytest.mark.skipif(
    not native_scan.available(), reason=f"native scan unavailable: {native_scan.unavailable_reason()}"
)


def scan_inputs(Bn, L, ED, N, *, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(Bn, L, ED, generator=g)
    delta = torch.nn.functional.softplus(torch.randn(Bn, L, ED, generator=g))
    A = -torch.rand(ED, N, generator=g) * 2 - 0.05
    B = torch.randn(Bn, L, N, generator=g)
    C = torch.randn(Bn, L, N, generator=g)
    D = torch.randn(ED, generator=g)
    return [t.requires_grad_() for t in (x, delta, A, B, C, D)]


def value_and_grads(ins, method):
    y = selective_scan(*ins, method=method)
    gy = torch.cos(torch.arange(y.numel(), dtype=y.dtype)).view_as(y)  # a fixed, non-uniform upstream gradient
    return [y.detach(), *torch.autograd.grad(y, ins, gy)]


@pytest.mark.parametrize("shape", [(96, 12, 128, 8), (5, 9, 6, 4), (1, 1, 3, 1), (3, 31, 33, 5), (2, 64, 17, 16)])
def test_native_matches_float64_reference(shape):
    ins = scan_inputs(*shape, seed=sum(shape))
    ref = value_and_grads([t.detach().double().requires_grad_() for t in ins], "sequential")
    got = value_and_grads(ins, "native")
    for name, a, r in zip(["y", "x", "delta", "A", "B", "C", "D"], got, ref, strict=True):
        assert a.dtype == torch.float32 and a.shape == r.shape
        scale = r.abs().max().item() + 1e-12
        err = (a.double() - r).abs().max().item() / scale
        assert err < 2e-6, f"{name}: relative error {err:.2e} against float64 at shape {shape}"


def test_auto_takes_native_for_float32_cpu_and_chunked_otherwise():
    ins = scan_inputs(4, 7, 5, 3)
    y = selective_scan(*ins)  # auto
    assert y.grad_fn.name().startswith("NativeSelectiveScan")
    y64 = selective_scan(*[t.detach().double() for t in ins])
    assert y64.dtype == torch.float64
    torch.testing.assert_close(y.detach().double(), y64, rtol=1e-5, atol=1e-5)
    with pytest.raises(RuntimeError, match="float32"):
        selective_scan(*[t.detach().double() for t in ins], method="native")


def test_noncontiguous_inputs_and_partial_requires_grad():
    x, delta, A, B, C, D = (t.detach() for t in scan_inputs(4, 7, 5, 3))
    xt = x.transpose(1, 2).contiguous().transpose(1, 2).requires_grad_()  # non-contiguous (B, L, ED)
    B2, C2 = torch.cat([B, C], dim=-1).split(3, dim=-1)  # non-contiguous views
    y = selective_scan(xt, delta, A, B2, C2, D, method="native")
    torch.testing.assert_close(y, selective_scan_reference(x, delta, A, B, C, D))
    (gx,) = torch.autograd.grad(y.sum(), [xt])
    x_ref = x.clone().requires_grad_()
    (gx_ref,) = torch.autograd.grad(selective_scan_reference(x_ref, delta, A, B, C, D).sum(), [x_ref])
    torch.testing.assert_close(gx, gx_ref)


def test_thread_count_changes_rounding_only_and_same_threads_same_bits():
    ins = scan_inputs(9, 11, 24, 6, seed=4)
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = value_and_grads(ins, "native")
        again = value_and_grads(ins, "native")
        torch.set_num_threads(2)
        two = value_and_grads(ins, "native")
    finally:
        torch.set_num_threads(before)
    for a, b, c in zip(one, again, two, strict=True):
        assert torch.equal(a, b)  # deterministic
        torch.testing.assert_close(a, c, rtol=1e-5, atol=1e-5)


def test_bf16_autocast_runs_the_scan_in_float32():
    torch.manual_seed(0)
    model = Mamba(MambaConfig(d_model=16, n_layers=2, d_state=4, bidirectional=True))
    x = torch.randn(3, 9, 16)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        y = model(x)
    y.float().square().sum().backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in model.parameters())
    torch.testing.assert_close(y.float(), model(x), rtol=0.1, atol=0.1)  # bf16 matmuls, same function


def test_model_with_native_equals_model_with_chunked():
    torch.manual_seed(1)
    fast = Mamba(MambaConfig(d_model=16, n_layers=2, d_state=4, bidirectional=True))
    x = torch.randn(3, 9, 16)
    y_native = fast(x)
    g_native = torch.autograd.grad(y_native.square().sum(), list(fast.parameters()))
    fast.config.scan = "chunked"  # the config object is shared by the layers
    y_chunked = fast(x)
    g_chunked = torch.autograd.grad(y_chunked.square().sum(), list(fast.parameters()))
    torch.testing.assert_close(y_native, y_chunked, rtol=1e-5, atol=1e-5)
    for a, b in zip(g_native, g_chunked, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)


def _run(code: str, **env: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        env={**os.environ, **env},
        capture_output=True,
        text=True,
        timeout=300,
    )


FALLBACK = """
    import warnings, torch
    from fim_predictor.model import native_scan
    from fim_predictor.model.selective_scan import selective_scan, selective_scan_reference
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        ok = native_scan.available()
    print("available", ok)
    print("reason", native_scan.unavailable_reason())
    print("warned", any("PyTorch scan" in str(w.message) for w in caught))
    g = torch.Generator().manual_seed(0)
    x, d = torch.randn(2, 5, 3, generator=g), torch.rand(2, 5, 3, generator=g)
    A, D = -torch.rand(3, 2, generator=g), torch.ones(3)
    B, C = torch.randn(2, 5, 2, generator=g), torch.randn(2, 5, 2, generator=g)
    y = selective_scan(x, d, A, B, C, D)
    print("close", torch.allclose(y, selective_scan_reference(x, d, A, B, C, D), atol=1e-6))
    try:
        selective_scan(x, d, A, B, C, D, method="native")
    except RuntimeError as e:
        print("native raises", str(e))
"""


def test_fallback_when_disabled(tmp_path):
    out = _run(FALLBACK, FIM_NATIVE_SCAN="0", FIM_CACHE_DIR=str(tmp_path)).stdout
    assert "available False" in out and "FIM_NATIVE_SCAN=0" in out and "close True" in out
    assert "native raises" in out
    assert not list(tmp_path.iterdir())  # nothing built


def test_fallback_without_a_compiler_warns_and_matches(tmp_path):
    proc = _run(FALLBACK, CC=str(tmp_path / "no-such-cc"), FIM_CACHE_DIR=str(tmp_path / "cache"))
    out = proc.stdout
    assert "available False" in out and "warned True" in out and "close True" in out, proc.stderr
    assert "native raises" in out
    assert not list((tmp_path / "cache").glob("*.so"))  # no half-written library left behind


def test_build_is_cached_and_reused(tmp_path):
    code = "from fim_predictor.model import native_scan; print(native_scan.available(), native_scan.cache_dir())"
    first = _run(code, FIM_CACHE_DIR=str(tmp_path))
    assert first.stdout.startswith("True"), first.stderr
    built = list(tmp_path.glob("fim_scan_*.so"))
    assert len(built) == 1
    stamp = built[0].stat().st_mtime_ns
    second = _run(code, FIM_CACHE_DIR=str(tmp_path))
    assert second.stdout.startswith("True")
    assert [p.stat().st_mtime_ns for p in tmp_path.glob("fim_scan_*.so")] == [stamp]  # not rebuilt


def test_loading_the_library_leaves_denormals_alone(tmp_path):
    # a library linked with -ffast-math by gcc < 13 sets flush-to-zero for the whole process when it loads
    code = """
        import torch
        from fim_predictor.model import native_scan
        assert native_scan.available()
        print("denormal", (torch.tensor([1e-40]) * 1.0).item() > 0.0)
    """
    out = _run(code, FIM_CACHE_DIR=str(tmp_path))
    assert "denormal True" in out.stdout, out.stderr
