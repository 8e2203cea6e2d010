"""benchmarks/latency.py runs end to end on the tiny preset (in process, gRPC, one parallel session) and its JSON
line has the documented keys with sane values; `--device cuda` without CUDA is a clear error. No speed assertions:
timings on a shared CPU say nothing about correctness."""

from __future__ import annotations

import importlib.util
import json
import math
import sys
from pathlib import Path

import pytest
import torch

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "latency.py"


def _load():
    spec = importlib.util.spec_from_file_location("w2vla_bench_latency", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def latency():
    return _load()


def _json_line(out: str) -> dict:
    lines = [ln for ln in out.strip().splitlines() if ln.strip()]
    assert lines, "the benchmark printed nothing"
    return json.loads(lines[-1])


def _positive(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x) and x > 0


def test_tiny_in_process_grpc_and_one_session(latency, capsys, tmp_path):
    plot = tmp_path / "latency.png"
    rc = latency.main(
        [
            "--preset",
            "tiny",
            "--device",
            "cpu",
            "--chunks",
            "5",
            "--warmup",
            "1",
            "--transports",
            "grpc",
            "--sessions",
            "1",
            "--max-batch",
            "2",
            "--threads",
            "2",
            "--plot",
            str(plot),
        ]
    )
    out = capsys.readouterr().out
    d = _json_line(out)
    for key in (
        "actions_per_s",
        "chunk_latency_ms",
        "stages",
        "transports",
        "parallel",
        "verified_80hz",
        "device",
        "preset",
        "threads",
    ):
        assert key in d, f"JSON line lacks {key!r}: {sorted(d)}"
    assert rc == (0 if d["verified_80hz"] else 1)
    assert d["device"] == "cpu" and d["preset"] == "tiny" and d["threads"] == 2
    assert _positive(d["actions_per_s"])
    lat = d["chunk_latency_ms"]
    assert all(_positive(lat[k]) for k in ("p50", "p90", "p99"))
    assert lat["p50"] <= lat["p90"] <= lat["p99"]
    # The rate is the chunk length over the p50 chunk latency.
    assert d["actions_per_s"] == pytest.approx(d["chunk_len"] * 1000.0 / lat["p50"], rel=1e-2)
    assert d["verified_80hz"] == (d["actions_per_s"] > 80.0)
    stages = d["stages"]
    model_stages = ("vlm", "wrist_encoder", "predictor_adapter", "action_head")
    assert all(_positive(stages[s]) for s in model_stages)
    # Every chunk's stages fit inside its wall time; the p50s do too (up to the spread of five samples).
    assert d["stage_sum_within_total"] is True
    assert sum(stages[s] for s in model_stages) <= lat["p99"]
    g = d["transports"]["grpc"]
    assert "skipped" not in g, g
    rt = g["round_trip_ms"]
    assert all(_positive(rt[k]) for k in ("p50", "p90", "p99"))
    assert math.isfinite(g["overhead_ms"]) and g["overhead_ms"] < rt["p50"]
    assert g["baseline"] == "separate" and g["overhead_le_1ms"] == (g["overhead_ms"] <= 1.0)
    # The bare gRPC baseline ran with the same payload and compute: a positive overhead, and ours = ovh - bare.
    assert _positive(g["bare_overhead_ms"]) and g["bare_overhead_ms"] < rt["p50"]
    assert g["overhead_over_bare_ms"] == pytest.approx(g["overhead_ms"] - g["bare_overhead_ms"], abs=2e-3)
    # ... and again with no compute in between (the transport alone, back to back).
    assert _positive(g["bare_no_compute_overhead_ms"]) and g["bare_no_compute_overhead_ms"] < rt["p50"]
    w = d["thread_wake_us"]  # the machine's thread hand-off, measured in the same run
    assert w["n"] == 300 and 0 < w["p10"] <= w["p50"] <= w["p90"], w
    assert "thread wake on this machine" in out
    assert d["malloc_tuned"] is True
    mem = d["memory"]  # on CPU only the host's peak RSS (the device columns are CUDA's allocator)
    assert _positive(mem["host_peak_rss_mib"]) and mem["peak_allocated_mib"] is None
    assert "memory: host peak RSS" in out
    par = d["parallel"]
    assert par["transport"] == "grpc"
    one = par["runs"]["1"]
    assert _positive(one["chunks_per_s"]) and one["actions_per_s"] == pytest.approx(
        one["chunks_per_s"] * d["chunk_len"], rel=1e-2
    )
    assert one["mean_batch_size"] == pytest.approx(1.0)
    assert plot.is_file() and plot.stat().st_size > 0
    assert "In process" in out and "grpc" in out  # the table came before the JSON line


def test_interleaved_baseline(latency, capsys):
    latency.main(
        [
            "--preset",
            "tiny",
            "--device",
            "cpu",
            "--chunks",
            "3",
            "--warmup",
            "1",
            "--transports",
            "grpc",
            "--sessions",
            "none",
            "--no-bare",
            "--plot",
            "none",
            "--baseline",
            "interleaved",
        ]
    )
    out = capsys.readouterr().out
    g = _json_line(out)["transports"]["grpc"]
    assert g["baseline"] == "interleaved" and _positive(g["inproc_act_p50_ms"])
    assert "each request after an in-process engine.act" in out


def test_json_only_prints_one_line(latency, capsys):
    latency.main(
        [
            "--preset",
            "tiny",
            "--device",
            "cpu",
            "--chunks",
            "2",
            "--warmup",
            "1",
            "--transports",
            "none",
            "--sessions",
            "none",
            "--plot",
            "none",
            "--json-only",
        ]
    )
    out = capsys.readouterr().out
    assert len(out.strip().splitlines()) == 1
    d = json.loads(out)
    assert d["transports"] == {} and d["parallel"] == {}


@pytest.mark.parametrize("dtype", ["bfloat16", "float16"])
def test_serving_dtype_and_compiled_loop_against_eager(latency, capsys, dtype):
    """--dtype and --compile reach the server's Engine (ServerConfig.dtype / .compile): the run reports the dtype, the
    compiled Euler loop is active and its chunk matches the eager loop's (head.eager_sampling()) on the same noise.
    aot_eager traces the loop as inductor would, without generating code (seconds on CPU)."""
    rc = latency.main(
        [
            "--preset",
            "tiny",
            "--device",
            "cpu",
            "--dtype",
            dtype,
            "--compile",
            "--compile-backend",
            "aot_eager",
            "--chunks",
            "2",
            "--warmup",
            "1",
            "--transports",
            "none",
            "--sessions",
            "none",
            "--plot",
            "none",
            "--json-only",
        ]
    )
    d = json.loads(capsys.readouterr().out)
    assert rc in (0, 1) and d["dtype"] == dtype
    c = d["compile"]
    assert c["requested"] and c["active"], c
    assert c["mode"] == "default" and c["backend"] == "aot_eager"
    assert _positive(c["compile_s"])
    assert c["max_abs_diff"] is not None and 0.0 <= c["max_abs_diff"] < 5e-2
    assert not any("differ" in n or "failed" in n for n in d["notes"]), d["notes"]
    assert all(_positive(d["stages"][s]) for s in ("vlm", "wrist_encoder", "predictor_adapter", "action_head"))


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--compile", "--compile-mode", "reduce-overhead"], "compile_mode"),  # CUDA graphs on CPU
        (["--compile", "--compile-backend", "no-such-backend"], "--compile-backend"),
    ],
)
def test_compile_options_that_cannot_run_are_clear_errors(latency, capsys, argv, message):
    rc = latency.main(["--preset", "tiny", "--device", "cpu", "--transports", "none", "--sessions", "none", *argv])
    err = capsys.readouterr().err
    assert rc == 2 and message in err, err


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the message on a machine without CUDA")
def test_cuda_without_cuda_is_a_clear_error(latency, capsys):
    rc = latency.main(["--device", "cuda", "--preset", "w2vla-4b", "--dtype", "bfloat16", "--compile"])
    err = capsys.readouterr().err
    assert rc == 2
    assert "--device cuda" in err and "CUDA is not available" in err


@pytest.mark.parametrize(
    "argv",
    [
        ["--transports", "grpc,carrier-pigeon"],
        ["--sessions", "1,x"],
        ["--chunks", "0"],
        ["--dtype", "float8"],
        ["--compile-mode", "fastest"],
        ["--ckpt", "a", "--preset", "tiny"],
    ],
)
def test_bad_arguments_exit_2(latency, argv):
    with pytest.raises(SystemExit) as e:
        latency.main(argv)
    assert e.value.code == 2


def test_missing_checkpoint_is_a_clear_error(latency, capsys, tmp_path):
    assert latency.main(["--ckpt", str(tmp_path / "nope"), "--transports", "none", "--sessions", "none"]) == 2
    assert "config.json" in capsys.readouterr().err


def test_codec_benchmark_reports_both_encoders_and_the_decode():
    """benchmarks/codec.py asserts the two encoders give the same message, then times them (a short run here)."""
    import json
    import subprocess
    import sys

    script = SCRIPT.parent / "codec.py"
    r = subprocess.run(
        [sys.executable, str(script), "--size", "32", "--calls", "5", "--rounds", "2"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["bytes"] > 2 * 32 * 32 * 3 and set(out["best_us"]) == {"encode_protobuf", "encode_framed", "decode"}
    assert all(v > 0 for v in out["best_us"].values())
    assert out["saved_us"] == out["best_us"]["encode_protobuf"] - out["best_us"]["encode_framed"]
