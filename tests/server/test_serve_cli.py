"""`w2vla-serve` as a subprocess: loads a checkpoint, logs each transport's real port, SIGTERM drains and exits 0;
argument handling and lazy transports in process."""

from __future__ import annotations

import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time

import grpc
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from w2vla_client import codec
from w2vla_client.proto.w2vla.v1 import policy_pb2 as pb
from w2vla_client.proto.w2vla.v1 import policy_pb2_grpc as rpc
from w2vla_server import args as cli_args
from w2vla_server import cli, launch
from w2vla_server.config import ServerConfig
from w2vla_server.testing import make_observation, start_server, tiny_checkpoint
from w2vla_server.transports.grpc_service import client_options


class Proc:
    """A running `python -m w2vla_server ...` whose stderr lines are collected by a thread."""

    def __init__(self, args: list[str]) -> None:
        env = dict(os.environ, PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1")
        self.p = subprocess.Popen(
            [sys.executable, "-m", "w2vla_server", *args],
            stderr=subprocess.PIPE,
            stdout=subprocess.DEVNULL,
            text=True,
            env=env,
        )
        self.lines: queue.Queue[str] = queue.Queue()
        self.log: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.p.stderr:
            self.log.append(line)
            self.lines.put(line)

    def wait_for(self, pattern: str, timeout: float = 60.0) -> re.Match:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=0.2)
            except queue.Empty:
                if self.p.poll() is not None:
                    break
                continue
            m = re.search(pattern, line)
            if m:
                return m
        raise AssertionError(f"{pattern!r} not logged; log:\n{''.join(self.log)}")

    def kill(self) -> None:
        if self.p.poll() is None:
            self.p.kill()
            self.p.wait(10)


def test_sigterm_drains_in_flight_requests_and_exits_0(tmp_path):
    ckpt = tiny_checkpoint(tmp_path / "ckpt", seed=2)
    proc = Proc(
        [
            "--ckpt",
            str(ckpt),
            "--grpc-port",
            "0",
            "--no-http",
            "--max-batch",
            "8",
            "--max-wait-ms",
            "600",
            "--seed",
            "0",
            "--device",
            "cpu",
        ]
    )
    try:
        port = int(proc.wait_for(r"grpc listening on grpc://127\.0\.0\.1:(\d+)").group(1))
        proc.wait_for(r"ready \(warm-up")
        ch = grpc.insecure_channel(f"127.0.0.1:{port}", options=client_options())
        grpc.channel_ready_future(ch).result(timeout=10)
        stub = rpc.PolicyServiceStub(ch)
        health = health_pb2_grpc.HealthStub(ch)
        assert health.Check(health_pb2.HealthCheckRequest(), timeout=5).status == health_pb2.HealthCheckResponse.SERVING
        md = codec.decode_metadata(stub.GetMetadata(pb.Empty(), timeout=5))
        assert md.model_id == "ckpt"
        a = stub.CreateSession(pb.CreateSessionRequest(), timeout=5).session_id
        b = stub.CreateSession(pb.CreateSessionRequest(), timeout=5).session_id
        stub.Act(codec.encode_observation(make_observation(md, b, 0)), timeout=10)
        # a's request now waits up to 600 ms for b to join its batch: SIGTERM arrives while it is in flight
        fut = stub.Act.future(codec.encode_observation(make_observation(md, a, 0)), timeout=10)
        time.sleep(0.2)
        proc.p.send_signal(signal.SIGTERM)
        chunk = codec.decode_chunk(fut.result(timeout=10))
        assert chunk.start_step == 0 and chunk.session_id == a
        assert proc.p.wait(timeout=20) == 0
        text = "".join(proc.log)
        assert "SIGTERM received: draining" in text and "stopped" in text and "Traceback" not in text
        ch.close()
    finally:
        proc.kill()


def test_argument_handling():
    a = cli_args.build_parser().parse_args(
        [
            "--no-http",
            "--grpc-port",
            "0",
            "--zenoh-listen",
            "tcp/127.0.0.1:0",
            "--openpi-key",
            "observation/image=main",
            "--token",
            "t",
            "--device",
            "cpu",
        ]
    )
    cfg = cli_args.config_from_args(a)
    assert cfg.http_port is None and cfg.grpc_port == 0 and cfg.zenoh and cfg.token == "t"
    assert cfg.enabled_transports() == ("grpc", "zenoh") and cfg.openpi_view_map == (("observation/image", "main"),)
    assert launch.transport_kwargs("zenoh", cfg)["listen"] == ["tcp/127.0.0.1:0"]
    d = cli_args.config_from_args(cli_args.build_parser().parse_args(["--device", "cpu"]))
    assert (d.host, d.grpc_port, d.http_port, d.openpi_port, d.starvla_port, d.zenoh) == (
        "127.0.0.1",
        50051,
        8000,
        None,
        None,
        False,
    )
    assert cli.main(["--no-grpc", "--no-http"]) == 2
    with pytest.raises(SystemExit):
        cli_args.build_parser().parse_args(["--grpc-port", "70000"])
    assert d.noise_scale is None  # the checkpoint's action_head.inference_noise_scale
    parse = cli_args.build_parser().parse_args
    assert cli_args.config_from_args(parse(["--device", "cpu", "--noise-scale", "0"])).noise_scale == 0.0
    with pytest.raises(ValueError, match="noise_scale"):
        cli_args.config_from_args(parse(["--device", "cpu", "--noise-scale", "-1"]))


def test_no_ckpt_falls_back_to_random_preset_with_a_warning(caplog, monkeypatch):
    """Without --ckpt and without a bundled checkpoint of the preset: random weights, said loudly. (The repository
    bundles a tiny checkpoint, so the test hides it rather than skipping.)"""
    monkeypatch.setattr(launch, "bundled_checkpoint", lambda preset: None)
    with caplog.at_level("WARNING", logger="w2vla_server"):
        model, source = launch.load_model(None, "tiny")
    assert "random tiny" in source and "RANDOM weights" in caplog.text
    assert type(model).__name__ == "W2VLA"


def test_every_transport_starts_lazily_on_port_0():
    for mod in ("fastapi", "uvicorn", "zenoh", "websockets", "msgpack"):
        pytest.importorskip(mod)
    with start_server(transports=("grpc", "http", "zenoh", "openpi", "starvla"), warmup=False) as s:
        assert set(s.handles) == {"grpc", "http", "zenoh", "openpi", "starvla"}
        assert all(int(h.port) > 0 for h in s.handles.values())
        assert s.http_url.startswith("http://127.0.0.1:") and s.openpi_url.startswith("ws://127.0.0.1:")
        assert s.zenoh_endpoint.startswith("tcp/127.0.0.1:")


def test_a_port_in_use_fails_with_a_clear_message(capsys):
    with start_server(transports=("grpc",), warmup=False) as s:
        cfg = ServerConfig(grpc_port=s.grpc_port, http_port=None)
        with pytest.raises(launch.TransportError, match="--grpc-port.*cannot listen"):
            launch.start_transports(s.engine, cfg)
    # a websocket port in use: the error came from the server thread as a RuntimeError, past start_transports'
    # handler, so w2vla-serve printed a traceback and left the engine open
    pytest.importorskip("websockets")
    with start_server(transports=("openpi",), warmup=False) as s:
        cfg = ServerConfig(grpc_port=None, http_port=None, openpi_port=s.handles["openpi"].port)
        closed = []

        class Engine:  # the server's engine, with close() recorded instead of done
            def __getattr__(self, name):
                return getattr(s.engine, name)

            def close(self, timeout=None):
                closed.append(timeout)

        assert launch.start_transports_or_report(Engine(), cfg, "w2vla-serve") is None
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("w2vla-serve: --openpi-port: ") and "did not start" in err[0]
        assert closed == [0]


def test_openpi_key_adds_to_the_default_table_and_a_bad_target_is_a_clear_error():
    pytest.importorskip("websockets")
    from w2vla_server.transports.openpi_ws import DEFAULT_KEY_MAP

    cfg = cli_args.config_from_args(
        cli_args.build_parser().parse_args(
            [
                "--no-grpc",
                "--no-http",
                "--openpi-port",
                "0",
                "--openpi-key",
                "observation/extra_cam=",
                "--openpi-key",
                "observation/image=wrist",
                "--device",
                "cpu",
            ]
        )
    )
    km = launch.transport_kwargs("openpi", cfg)["key_map"]
    # The defaults stay (LIBERO's prompt and state, ALOHA's cameras); the given entries add or override.
    assert km["prompt"] == "instruction" and km["images/cam_high"] == DEFAULT_KEY_MAP["images/cam_high"]
    assert km["observation/extra_cam"] is None and km["observation/image"] == "wrist"
    # A target that is not a view of the model: one line naming the flag and the target, no traceback, no abort.
    with start_server(transports=("grpc",), warmup=False) as s:
        bad = ServerConfig(
            grpc_port=None, http_port=None, openpi_port=0, openpi_view_map=(("observation/image", "nope"),)
        )
        with pytest.raises(launch.TransportError, match=r"--openpi-port: key_map: targets .*'nope'"):
            launch.start_transports(s.engine, bad)


def test_a_missing_extra_is_one_line_naming_the_install(monkeypatch, capsys):
    """A transport whose packages are not installed stops w2vla-serve before the model loads, with the extra to
    install (exit 2, no traceback); the default HTTP port is simply left off in that install."""
    monkeypatch.setitem(launch.REQUIRES, "http", ("fastapi", "no_such_module_w2vla"))
    assert cli.main(["--no-grpc", "--http-port", "0"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == (
        "w2vla-serve: --http-port needs the Python package 'no_such_module_w2vla', which is not "
        "installed: pip install 'w2vla[http]'"
    ), err
    with pytest.raises(launch.TransportError, match=r"pip install 'w2vla\[http\]'"):
        launch._import("http")
    cfg = cli_args.config_from_args(cli_args.build_parser().parse_args(["--device", "cpu"]))
    assert cfg.http_port is None and cfg.grpc_port == 50051  # base install: gRPC alone, HTTP off with a warning
    monkeypatch.setitem(launch.REQUIRES, "http", ("fastapi", "uvicorn"))
    cfg = cli_args.config_from_args(cli_args.build_parser().parse_args(["--device", "cpu"]))
    assert cfg.http_port == 8000


def test_openpi_episode_gap_flag_reaches_the_transport():
    """`--openpi-episode-gap-s 1.0` (LIBERO's pause between same-task trials is shorter than the default)."""
    parse = cli_args.build_parser().parse_args
    cfg = cli_args.config_from_args(parse(["--no-http", "--openpi-port", "0", "--openpi-episode-gap-s", "1.0"]))
    assert launch.transport_kwargs("openpi", cfg)["episode_gap_s"] == 1.0
    default = cli_args.config_from_args(parse(["--no-http", "--openpi-port", "0"]))
    assert launch.transport_kwargs("openpi", default)["episode_gap_s"] is None  # the transport's own default
    with pytest.raises(ValueError, match="openpi_episode_gap_s: expected None .* or seconds >= 0"):
        cli_args.config_from_args(parse(["--openpi-episode-gap-s", "-1"]))


def test_http_read_deadlines_and_json_workers_reach_the_transport():
    parse = cli_args.build_parser().parse_args
    cfg = cli_args.config_from_args(
        parse(
            [
                "--http-port",
                "0",
                "--http-header-timeout-s",
                "2",
                "--http-body-timeout-s",
                "0",
                "--http-json-workers",
                "0",
            ]
        )
    )
    kw = launch.transport_kwargs("http", cfg)
    assert kw["header_timeout_s"] == 2.0 and kw["body_timeout_s"] is None and kw["json_workers"] == 0
    d = launch.transport_kwargs("http", cli_args.config_from_args(parse(["--http-port", "0"])))
    assert (d["header_timeout_s"], d["body_timeout_s"], d["json_workers"]) == (10.0, 30.0, 1)
    with pytest.raises(ValueError, match="http_body_timeout_s: expected seconds >= 0"):
        cli_args.config_from_args(parse(["--http-body-timeout-s", "-1"]))


def test_grpc_admission_limits_reach_the_transport():
    parse = cli_args.build_parser().parse_args
    argv = ["--no-http", "--grpc-max-calls-per-peer", "4", "--grpc-max-streams-per-peer", "2"]
    argv += ["--grpc-max-control-calls", "6", "--grpc-message-timeout-s", "0", "--grpc-idle-timeout-s", "5"]
    kw = launch.transport_kwargs("grpc", cli_args.config_from_args(parse(argv)))
    assert (kw["max_calls_per_peer"], kw["max_streams_per_peer"], kw["max_control_calls"]) == (4, 2, 6)
    assert (kw["message_timeout_s"], kw["idle_timeout_s"]) == (0.0, 5.0)
    d = launch.transport_kwargs("grpc", cli_args.config_from_args(parse(["--no-http"])))
    assert (d["max_calls_per_peer"], d["max_streams_per_peer"], d["max_control_calls"]) == (16, 8, 16)
    with pytest.raises(ValueError, match="grpc_max_streams_per_peer: expected an int >= 1"):
        cli_args.config_from_args(parse(["--grpc-max-streams-per-peer", "0"]))


def test_http_connection_caps_and_tls_flags_reach_the_transports(tmp_path):
    parse = cli_args.build_parser().parse_args
    argv = ["--http-port", "0", "--http-max-connections", "32", "--http-max-connections-per-client", "4"]
    kw = launch.transport_kwargs("http", cli_args.config_from_args(parse(argv)))
    assert (kw["max_connections"], kw["max_connections_per_client"], kw["tls"]) == (32, 4, None)
    d = launch.transport_kwargs("http", cli_args.config_from_args(parse(["--http-port", "0"])))
    assert (d["max_connections"], d["max_connections_per_client"]) == (256, 64)
    with pytest.raises(ValueError, match="http_max_connections_per_client: expected an int >= 1"):
        cli_args.config_from_args(parse(["--http-max-connections-per-client", "0"]))

    cert, key = str(tmp_path / "c.pem"), str(tmp_path / "k.pem")
    cfg = cli_args.config_from_args(parse(["--openpi-port", "0", "--tls-cert", cert, "--tls-key", key]))
    for name in ("grpc", "http", "openpi", "starvla"):
        tls = launch.transport_kwargs(name, cfg)["tls"]
        assert (tls.cert, tls.key) == (cert, key)
    assert "tls" not in launch.transport_kwargs("zenoh", cfg)
    with pytest.raises(ValueError, match="tls_key: expected both tls_cert and tls_key"):
        cli_args.config_from_args(parse(["--tls-cert", cert]))


def test_an_unreadable_tls_file_is_one_line_naming_the_flag(tmp_path):
    """The server refuses to start, naming --tls-cert and the path, with no traceback."""
    missing = tmp_path / "nope.pem"
    argv = [sys.executable, "-m", "w2vla_server.cli", "--no-http", "--grpc-port", "0", "--no-warmup"]
    r = subprocess.run(
        [*argv, "--tls-cert", str(missing), "--tls-key", str(missing)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode != 0
    assert "--tls-cert" in r.stderr and str(missing) in r.stderr
    assert "Traceback" not in r.stderr


def test_a_paper_size_preset_without_weights_is_refused_in_one_line(capsys):
    """`w2vla-serve --preset w2vla-4b` with no --ckpt would serve a random 4.97B model: refused before anything is
    built, naming --ckpt and --allow-random-init; the tiny preset and an explicit opt-in are not refused."""
    rc = cli.main(["--preset", "w2vla-4b", "--no-http", "--grpc-port", "0"])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--ckpt" in err[0] and "--allow-random-init" in err[0] and "random weights" in err[0]
    assert launch.random_weights_refusal(None, "w2vla-4b", allow_random_init=True) is None
    assert launch.random_weights_refusal(None, "tiny", allow_random_init=False) is None
    assert launch.random_weights_refusal("/some/ckpt", "w2vla-4b", allow_random_init=False) is None
    rc = cli.main(["--preset", "nope", "--no-http", "--grpc-port", "0"])
    assert rc == 2 and "nope" in capsys.readouterr().err


def test_device_cuda_on_a_torch_without_cuda_is_one_line(capsys):
    """`--device cuda` with a CPU build of torch: model.to("cuda") raised torch's AssertionError, outside the
    (OSError, ValueError) the entry points report, so w2vla-serve printed a traceback."""
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA: the refusal does not apply")
    assert cli.main(["--device", "cuda", "--no-http", "--grpc-port", "0", "--no-warmup"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--device" in err[0] and "'cuda'" in err[0] and "--device cpu" in err[0], err


def test_nice_out_of_range_is_one_line_before_the_model_loads(capsys, monkeypatch):
    monkeypatch.setattr(cli, "load_model_from_args", lambda *a: pytest.fail("the model loaded"))
    assert cli.main(["--nice", "20", "--no-http", "--grpc-port", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["w2vla-serve: --nice: expected an integer in -20..19, got 20"], err


def test_zenoh_fanout_serve_applies_nice_too(capsys, monkeypatch):
    """`zenoh_fanout serve` takes w2vla-serve's flags: --nice was parsed and ignored there."""
    pytest.importorskip("zenoh")
    from w2vla_server import launch
    from w2vla_server.scale import zenoh_fanout

    monkeypatch.setattr(launch, "load_model_from_args", lambda *a: pytest.fail("the model loaded"))
    argv = ["serve", "--router", "tcp/127.0.0.1:1", "--name", "a", "--nice", "20", "--no-http", "--no-grpc"]
    assert zenoh_fanout.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["zenoh_fanout serve: --nice: expected an integer in -20..19, got 20"], err
