"""train.precision: fp32 / bf16 autocast / auto, the CPU detected from its flags, the IRL solve kept in float32."""

from __future__ import annotations

import pytest
import torch
from test_model_support import one_torch_thread, tiny_batch, tiny_config  # noqa: F401 (autouse fixture)

from fim_predictor.model.fim import FiMModel
from fim_predictor.training import ConfigError, load_config
from fim_predictor.training.precision import autocast, cpu_has_bf16, resolve_precision

CPU = torch.device("cpu")


def _cpuinfo(tmp_path, flags: str):
    path = tmp_path / "cpuinfo"
    path.write_text(f"processor\t: 0\nvendor_id\t: AuthenticAMD\nflags\t\t: fpu sse avx2 {flags}\n\n")
    return path


def test_cpu_flags_decide(tmp_path) -> None:
    with_bf16 = _cpuinfo(tmp_path, "avx512f avx512_bf16")
    assert cpu_has_bf16(with_bf16)
    assert resolve_precision("auto", CPU, cpuinfo=with_bf16) == "bf16"
    plain = _cpuinfo(tmp_path, "avx512f")
    assert not cpu_has_bf16(plain)
    assert resolve_precision("auto", CPU, cpuinfo=plain) == "fp32"  # falls back without a word
    with pytest.raises(ValueError, match="neither AVX512-BF16 nor AMX-BF16"):
        resolve_precision("bf16", CPU, cpuinfo=plain)
    assert not cpu_has_bf16(tmp_path / "missing")
    assert resolve_precision("fp32", CPU, cpuinfo=with_bf16) == "fp32"
    with pytest.raises(ValueError, match="must be one of"):
        resolve_precision("fp16", CPU)


def test_config_checks_the_choice(tmp_path) -> None:
    from test_train_config import tiny_yaml

    yaml = tiny_yaml(tmp_path / "c.yaml", tmp_path / "run", tmp_path / "cache")
    with pytest.raises(ConfigError, match="train.precision must be one of"):
        load_config(yaml, ["train.precision=fp16"])
    assert load_config(yaml, ["train.precision=auto"])["train"]["precision"] == "auto"


@pytest.mark.skipif(not cpu_has_bf16(), reason="this CPU has no native bfloat16")
def test_bf16_step_keeps_the_irl_solve_in_float32() -> None:
    config = tiny_config()
    torch.manual_seed(0)
    model = FiMModel(config).train()
    batch = tiny_batch(config)
    with autocast("bf16", CPU):
        out = model(batch, generator=torch.Generator().manual_seed(0))
        losses = model.loss(batch, out)
    assert out.reward.dtype == torch.float32 and out.irl_nll.dtype == torch.float32
    assert out.grt_positions.dtype == torch.float32
    assert torch.isfinite(losses.total)
    losses.total.backward()
    assert all(p.grad is None or p.grad.dtype == torch.float32 for p in model.parameters())
    with torch.no_grad():  # the same weights in float32 give nearly the same loss
        reference = model.loss(batch, model(batch, generator=torch.Generator().manual_seed(0))).total
    assert float(losses.total.detach()) == pytest.approx(float(reference), rel=0.05)
