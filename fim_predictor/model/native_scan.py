"""The selective scan as one fused C loop, compiled on first use, with a clean fallback.

The recurrence is that of :mod:`fim_predictor.model.selective_scan`::

    h_t = exp(delta_t * A) * h_{t-1} + delta_t * B_t * x_t        h_{-1} = 0
    y_t = sum_n C_t[n] * h_t[:, n] + D * x_t

Why a C loop: the chunked PyTorch scan builds ``(b, L, ED, N)`` buffers and walks them a dozen times per call
(about 17 ms forward + backward for the mode decoder's 96 sequences x 12 tokens x 128 channels x 8 states on one
AVX-512 core, 4 calls per training step). Here one sequence's state ``(ED, N)`` (4 KiB at ED 128, N 8) stays in L1
while the loop walks time, and the backward keeps that sequence's ``L`` states (48 KiB) to run the adjoint
recurrence ``g_t = C_t gy_t + exp(delta_{t+1} A) g_{t+1}`` in place; no tensor of ``(B, L, ED, N)`` is ever built.
Sequences are split over OpenMP threads (``torch.get_num_threads()``); ``dA`` and ``dD`` are summed per thread
and then over threads, so a result does not depend on the thread count beyond float rounding.

Building: the source below is compiled once per machine with the system C compiler (``$CC`` or ``cc``,
``-O3 -march=native -ffast-math -fopenmp``, then without OpenMP, then without ``-march=native`` where the compiler
refuses them) into ``$FIM_CACHE_DIR`` (default ``~/.cache/fim``), keyed by a hash of the source,
the flags and the CPU's model and flags, written then renamed so two processes never load half a file. Plain
ctypes calls it on the tensors' data pointers: no torch headers, so the build takes about a second. Where there is
no compiler, the build fails or ``FIM_NATIVE_SCAN=0`` is set, :func:`available` is False and
:func:`fim_predictor.model.selective_scan.selective_scan` uses the chunked PyTorch scan, which gives the same values
to float rounding (``tests/test_native_scan.py``). Only float32 CPU tensors take this path.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import threading
import warnings
from pathlib import Path

import torch
from torch.autograd.function import once_differentiable

_SOURCE = r"""
#include <math.h>
#include <string.h>
#include <stdint.h>
#ifdef _OPENMP
#include <omp.h>
#endif

/* Shapes: x, delta, y (Bn, L, ED); A (ED, N); B, C (Bn, L, N); D (ED). Row-major, contiguous. */
void fim_scan_forward(const float *x, const float *delta, const float *A, const float *B, const float *C,
                      const float *D, float *y, int64_t Bn, int64_t L, int64_t ED, int64_t N, int threads,
                      float *scratch /* threads * ED * N */) {
#pragma omp parallel for num_threads(threads) schedule(static) if (threads > 1)
    for (int64_t b = 0; b < Bn; ++b) {
        int tid = 0;
#ifdef _OPENMP
        tid = omp_get_thread_num();
#endif
        float *h = scratch + (int64_t)tid * ED * N;
        memset(h, 0, sizeof(float) * ED * N);
        for (int64_t t = 0; t < L; ++t) {
            const float *xt = x + (b * L + t) * ED, *dt = delta + (b * L + t) * ED;
            const float *Bt = B + (b * L + t) * N, *Ct = C + (b * L + t) * N;
            float *yt = y + (b * L + t) * ED;
            for (int64_t e = 0; e < ED; ++e) {
                const float d = dt[e], dx = d * xt[e];
                const float *Ae = A + e * N;
                float *he = h + e * N;
                float acc = 0.0f;
                for (int64_t n = 0; n < N; ++n) {
                    he[n] = expf(d * Ae[n]) * he[n] + dx * Bt[n];
                    acc += Ct[n] * he[n];
                }
                yt[e] = acc + D[e] * xt[e];
            }
        }
    }
}

/* Gradients of sum(gy * y). gx, gdelta (Bn, L, ED); gB, gC (Bn, L, N) are overwritten; gA_part (threads, ED, N)
   and gD_part (threads, ED) must be zero on entry and are summed over threads by the caller. scratch holds, per
   thread, 2 * L * ED * N + 2 * ED * N floats: the states, the decays, the adjoint and a zero state. */
void fim_scan_backward(const float *x, const float *delta, const float *A, const float *B, const float *C,
                       const float *D, const float *gy, float *gx, float *gdelta, float *gB, float *gC,
                       float *gA_part, float *gD_part, int64_t Bn, int64_t L, int64_t ED, int64_t N, int threads,
                       float *scratch) {
    const int64_t EN = ED * N;
#pragma omp parallel for num_threads(threads) schedule(static) if (threads > 1)
    for (int64_t b = 0; b < Bn; ++b) {
        int tid = 0;
#ifdef _OPENMP
        tid = omp_get_thread_num();
#endif
        float *hs = scratch + (int64_t)tid * (2 * L + 2) * EN; /* (L, ED, N) states h_t */
        float *dec = hs + L * EN;                             /* (L, ED, N) decays exp(delta_t A) */
        float *g = dec + L * EN;                              /* (ED, N) adjoint dLoss/dh_t */
        float *zero = g + EN;                                 /* (ED, N) h_{-1} = 0 */
        float *gA = gA_part + (int64_t)tid * EN;
        float *gD = gD_part + (int64_t)tid * ED;
        memset(g, 0, sizeof(float) * 2 * EN);
        for (int64_t t = 0; t < L; ++t) { /* the states again (nothing but the inputs was saved) */
            const float *xt = x + (b * L + t) * ED, *dt = delta + (b * L + t) * ED, *Bt = B + (b * L + t) * N;
            float *ht = hs + t * EN, *dct = dec + t * EN;
            const float *hp = t > 0 ? hs + (t - 1) * EN : zero;
            for (int64_t e = 0; e < ED; ++e) {
                const float d = dt[e], dx = d * xt[e];
                for (int64_t n = 0; n < N; ++n) {
                    const float decay = expf(d * A[e * N + n]);
                    dct[e * N + n] = decay;
                    ht[e * N + n] = decay * hp[e * N + n] + dx * Bt[n];
                }
            }
        }
        for (int64_t t = L - 1; t >= 0; --t) {
            const int64_t row = b * L + t;
            const float *xt = x + row * ED, *dt = delta + row * ED, *Bt = B + row * N, *Ct = C + row * N;
            const float *gyt = gy + row * ED;
            const float *ht = hs + t * EN, *dct = dec + t * EN;
            const float *hp = t > 0 ? hs + (t - 1) * EN : zero;
            const float *dnx = t < L - 1 ? dec + (t + 1) * EN : zero; /* g is zero at t = L - 1 anyway */
            float *gBt = gB + row * N, *gCt = gC + row * N;
            for (int64_t n = 0; n < N; ++n) { gBt[n] = 0.0f; gCt[n] = 0.0f; }
            for (int64_t e = 0; e < ED; ++e) {
                const float d = dt[e], xv = xt[e], gyv = gyt[e], dx = d * xv;
                const float *Ae = A + e * N, *he = ht + e * N, *hpe = hp + e * N;
                const float *dce = dct + e * N, *dne = dnx + e * N;
                float *ge = g + e * N, *gAe = gA + e * N;
                float gdx = 0.0f, gdA = 0.0f;
                for (int64_t n = 0; n < N; ++n) {
                    const float gn = gyv * Ct[n] + dne[n] * ge[n]; /* dLoss/dh_t */
                    const float q = gn * hpe[n] * dce[n];          /* dLoss/d(delta_t A) */
                    ge[n] = gn;
                    gdx += gn * Bt[n];
                    gdA += q * Ae[n];
                    gAe[n] += q * d;
                    gBt[n] += gn * dx;
                    gCt[n] += gyv * he[n];
                }
                gx[row * ED + e] = gdx * d + gyv * D[e];
                gdelta[row * ED + e] = gdx * xv + gdA;
                gD[e] += gyv * xv;
            }
        }
    }
}
"""

_FLAGS = ("-O3", "-march=native", "-ffast-math", "-fPIC", "-fopenmp")  # compile only: see _build on linking
_LOCK = threading.Lock()
_LIB: ctypes.CDLL | None = None
_TRIED = False
_ERROR: str | None = None


def _cpu_key() -> str:
    """The CPU's model and instruction-set flags: a library built with -march=native runs only there."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        lines = []
    keep = [line for line in lines if line.startswith(("model name", "flags"))][:2]
    return platform.machine() + "|" + "|".join(keep)


def cache_dir() -> Path:
    """Where the compiled library lives: ``$FIM_CACHE_DIR`` or ``~/.cache/fim``."""
    return Path(os.environ.get("FIM_CACHE_DIR") or Path.home() / ".cache" / "fim")


def _build() -> ctypes.CDLL:
    compiler = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if not compiler:
        raise OSError("no C compiler found (set $CC or install gcc)")
    key = hashlib.sha256("\n".join([_SOURCE, " ".join(_FLAGS), compiler, _cpu_key()]).encode()).hexdigest()[:16]
    path = cache_dir() / f"fim_scan_{key}.so"
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=path.parent) as tmp:
            src = Path(tmp) / "fim_scan.c"
            src.write_text(_SOURCE)
            out, obj = Path(tmp) / path.name, Path(tmp) / "fim_scan.o"
            for drop in ((), ("-fopenmp",), ("-fopenmp", "-march=native")):  # e.g. Apple clang has no OpenMP
                flags = [f for f in _FLAGS if f not in drop]
                # linked without -ffast-math: gcc < 13 would add crtfastmath.o to the library, whose loading sets
                # flush-to-zero for the whole process (every float op of torch and numpy after it)
                link = ["-fopenmp"] if "-fopenmp" in flags else []
                proc = subprocess.run(
                    [compiler, *flags, "-c", str(src), "-o", str(obj)], capture_output=True, text=True, timeout=120
                )
                if proc.returncode == 0:
                    proc = subprocess.run(
                        [compiler, "-shared", *link, str(obj), "-o", str(out), "-lm"],
                        capture_output=True,
                        text=True,
                        timeout=120,
                    )
                if proc.returncode == 0:
                    break
            else:
                raise OSError(f"{compiler} failed on the native scan: {proc.stderr.strip()[-500:]}")
            os.replace(out, path)  # atomic: a concurrent loader sees no file or the whole file
    lib = ctypes.CDLL(str(path))
    i64, ptr = ctypes.c_int64, ctypes.c_void_p
    lib.fim_scan_forward.argtypes = [ptr] * 7 + [i64] * 4 + [ctypes.c_int, ptr]
    lib.fim_scan_forward.restype = None
    lib.fim_scan_backward.argtypes = [ptr] * 13 + [i64] * 4 + [ctypes.c_int, ptr]
    lib.fim_scan_backward.restype = None
    return lib


def _library() -> ctypes.CDLL | None:
    global _LIB, _TRIED, _ERROR
    if _TRIED:
        return _LIB
    with _LOCK:
        if not _TRIED:
            if os.environ.get("FIM_NATIVE_SCAN", "1") == "0":
                _ERROR = "disabled by FIM_NATIVE_SCAN=0"
            else:
                try:
                    _LIB = _build()
                except (OSError, subprocess.SubprocessError) as error:
                    _ERROR = str(error)
                    warnings.warn(
                        f"fim: the native selective scan is unavailable ({error}); using the PyTorch scan",
                        RuntimeWarning,
                        stacklevel=3,
                    )
            _TRIED = True
    return _LIB


def available() -> bool:
    """True when the compiled scan loaded (built on first call); see :func:`unavailable_reason` otherwise."""
    return _library() is not None


def unavailable_reason() -> str | None:
    """Why :func:`available` is False (None when it is True or was not asked yet)."""
    _library()
    return _ERROR


def supports(*tensors: torch.Tensor) -> bool:
    """True when the native scan can take these inputs: float32 CPU tensors and a loaded library."""
    return all(t.device.type == "cpu" and t.dtype == torch.float32 for t in tensors) and available()


def _p(t: torch.Tensor) -> int:
    return t.data_ptr()


class NativeSelectiveScan(torch.autograd.Function):
    """The fused C scan and its hand-written backward; inputs must be contiguous float32 CPU tensors."""

    @staticmethod
    def forward(ctx, x, delta, A, B, C, D):  # noqa: D102 (autograd.Function)
        lib = _library()
        assert lib is not None  # the caller checked supports()
        Bn, L, ED = x.shape
        N = A.shape[1]
        threads = max(1, min(torch.get_num_threads(), Bn))
        y = torch.empty_like(x)  # y: (B, L, ED)
        scratch = x.new_empty(threads * ED * N)  # per thread: one (ED, N) state
        lib.fim_scan_forward(_p(x), _p(delta), _p(A), _p(B), _p(C), _p(D), _p(y), Bn, L, ED, N, threads, _p(scratch))
        ctx.save_for_backward(x, delta, A, B, C, D)
        return y

    @staticmethod
    @once_differentiable
    def backward(ctx, gy):  # noqa: D102 (autograd.Function)
        lib = _library()
        x, delta, A, B, C, D = ctx.saved_tensors
        gy = gy.contiguous().float()  # gy: (B, L, ED)
        Bn, L, ED = x.shape
        N = A.shape[1]
        threads = max(1, min(torch.get_num_threads(), Bn))
        gx, gdelta = torch.empty_like(x), torch.empty_like(delta)  # (B, L, ED)
        gB, gC = torch.empty_like(B), torch.empty_like(C)  # (B, L, N)
        gA_part = A.new_zeros(threads, ED, N)  # per-thread sums of dA
        gD_part = D.new_zeros(threads, ED)  # per-thread sums of dD
        scratch = x.new_empty(threads * (2 * L + 2) * ED * N)  # per thread: states, decays, adjoint, zeros
        lib.fim_scan_backward(
            _p(x), _p(delta), _p(A), _p(B), _p(C), _p(D), _p(gy), _p(gx), _p(gdelta), _p(gB), _p(gC),
            _p(gA_part), _p(gD_part), Bn, L, ED, N, threads, _p(scratch),
        )  # fmt: skip
        return gx, gdelta, gA_part.sum(0), gB, gC, gD_part.sum(0)
