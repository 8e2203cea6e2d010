"""Serving dtype and torch.compile: `ServerConfig.dtype` / `w2vla-serve --dtype` (bf16 and fp16 chunks close to fp32's,
float32 on the wire) and `ServerConfig.compile` / `--compile` (the compiled Euler loop gives eager's chunk).

Tolerances (tiny preset, normalized actions up to ~2.3, 4 Euler steps): bfloat16 within 0.02 of float32, float16
within 0.003 (measured 0.0013-0.0028 and 0.0002-0.0003 over 3 chunks; bf16 keeps 8 mantissa bits, fp16 11).
Compiled vs eager: 1e-5 (same float32 arithmetic).
The compile tests trace with torch.compile's "eager" backend: inductor's code generation took 237 s for the first
tiny chunk on the shared 2-core VM, too slow for a test; the GPU check (benchmarks/gpu_check.sh) runs inductor.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from w2vla_core.batch import random_batch
from w2vla_server import args as cli_args
from w2vla_server import cli
from w2vla_server.config import COMPILE_MODES, ServerConfig
from w2vla_server.engine import Engine
from w2vla_server.testing import make_observation, tiny_model


def _chunks(cfg: ServerConfig, steps: int = 3) -> tuple[Engine, list[np.ndarray]]:
    """Start an engine on a fresh tiny model and act `steps` steps of one session (normalized actions)."""
    eng = Engine(tiny_model(seed=3), cfg).start()
    try:
        md = eng.metadata
        sid = eng.create_session("robot-1").session_id
        out = []
        for t in range(steps):
            c = eng.act(make_observation(md, sid, t, seed=t), normalized=True)
            assert c.actions.dtype == np.float32  # the wire dtype whatever the serving dtype
            out.append(c.actions)
        return eng, out
    finally:
        eng.close()


def test_bf16_and_fp16_serving_close_to_fp32():
    base = dict(seed=7, max_batch=2, num_steps=4)
    eng32, ref = _chunks(ServerConfig(**base))
    assert eng32.dtype == torch.float32 and "float32, eager" in eng32.precision
    for name, tol in (("bfloat16", 0.02), ("float16", 0.003)):
        eng, got = _chunks(ServerConfig(dtype=name, **base))
        dtypes = {p.dtype for p in eng.model.parameters()}
        assert dtypes == {getattr(torch, name)}, f"{name}: every weight cast, got {dtypes}"
        diff = max(float(np.abs(a - b).max()) for a, b in zip(got, ref, strict=True))
        assert 0 < diff <= tol, f"{name}: max |chunk - fp32 chunk| = {diff:.4g} (tolerance {tol})"
        assert f'dtype="{name}"' in eng.metrics_text()
        assert eng.precision.startswith(f"{name}, eager")


def test_compiled_engine_gives_eager_chunks():
    base = dict(seed=5, max_batch=1, num_steps=2)
    eng_e, ref = _chunks(ServerConfig(**base), steps=2)
    assert not eng_e.compiled and 'compiled="false"' in eng_e.metrics_text()
    eng = Engine(tiny_model(seed=3), ServerConfig(compile=True, compile_backend="eager", **base))
    head = eng.model.action_head
    calls = []
    compiled = head._sampler
    head._sampler = lambda *a: calls.append(a[0].shape) or compiled(*a)  # count the compiled loop's calls
    eng.start()
    try:
        assert eng.ready and calls, "the warm-up runs (and so compiles) the compiled loop"
        n_warm = len(calls)
        md = eng.metadata
        sid = eng.create_session("robot-1").session_id
        got = [eng.act(make_observation(md, sid, t, seed=t), normalized=True).actions for t in range(2)]
    finally:
        eng.close()
    assert len(calls) == n_warm + 2, "each chunk ran the compiled loop"
    for a, b in zip(got, ref, strict=True):
        np.testing.assert_allclose(a, b, atol=1e-5, rtol=0)
    assert eng.compiled and eng.precision == "float32, compiled (default, eager)"
    assert 'compiled="true",compile_mode="default"' in eng.metrics_text()
    b = random_batch(eng.model.cfg, 1, training=False, seed=2)
    noise = torch.randn(1, md.action_horizon, md.action_dim, generator=torch.Generator().manual_seed(0))
    n = len(calls)
    with head.eager_sampling():  # the switch the latency benchmark compares with
        eager, _ = eng.infer_staged(b, noise=noise)
    assert len(calls) == n
    comp, _ = eng.infer_staged(b, noise=noise)
    assert len(calls) == n + 1 and torch.allclose(comp, eager, atol=1e-5, rtol=0)


def test_cuda_graph_modes_refused_without_cuda():
    with pytest.raises(ValueError, match="compile_mode"):
        ServerConfig(compile=True, compile_mode="reduce-overhead", device="cpu")
    head = tiny_model().action_head
    with pytest.raises(ValueError, match="CUDA"):
        head.compile_sampler("max-autotune")
    with pytest.raises(ValueError, match="compile mode"):
        head.compile_sampler("fast")
    assert COMPILE_MODES == __import__("w2vla_core.action_head.flow_head", fromlist=["x"]).COMPILE_MODES


def test_cli_flags_to_config(capsys):
    parse = cli_args.build_parser().parse_args
    cfg = cli_args.config_from_args(parse(["--device", "cpu", "--no-http"]))
    assert (cfg.dtype, cfg.compile, cfg.compile_mode_in_force) == ("float32", False, "default")
    cfg = cli_args.config_from_args(parse(["--device", "cpu", "--dtype", "bfloat16", "--compile"]))
    assert (cfg.dtype, cfg.compile, cfg.compile_backend) == ("bfloat16", True, "inductor")
    cfg = cli_args.config_from_args(parse(["--device", "cpu", "--compile-backend", "aot_eager"]))
    assert cfg.compile, "--compile-backend implies --compile"
    assert cli_args.resolve_dtype("auto", "cuda:1") == "bfloat16"
    assert cli_args.resolve_dtype("auto", "cpu") == "float32"
    rc = cli.main(["--device", "cpu", "--no-http", "--compile-mode", "reduce-overhead"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "compile_mode" in err[0] and "CUDA" in err[0], err
    with pytest.raises(SystemExit):
        parse(["--dtype", "float64"])
