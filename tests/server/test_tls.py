"""TLS on every transport that serves it (gRPC, HTTPS, wss for openpi and StarVLA), with a self-signed certificate
made here: the robot client checks the server against it, a plaintext client is refused, bad files are a clear
error naming the flag."""

from __future__ import annotations

import contextlib
import shutil
import ssl
import subprocess

import numpy as np
import pytest
from support import FakeEngine, make_obs

from w2vla_client import W2VLAClient, errors
from w2vla_server.transports.edge import TLSFiles
from w2vla_server.transports.grpc_service import serve_grpc

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command")


@pytest.fixture(scope="module")
def cert(tmp_path_factory) -> TLSFiles:
    d = tmp_path_factory.mktemp("tls")
    key, crt = d / "server.key", d / "server.crt"
    subprocess.run(
        ["openssl", "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes", "-days", "1"]
        + ["-keyout", str(key), "-out", str(crt), "-subj", "/CN=localhost"]
        + ["-addext", "subjectAltName=DNS:localhost,IP:127.0.0.1"],
        check=True,
        capture_output=True,
        timeout=60,
    )
    return TLSFiles(cert=str(crt), key=str(key))


def _act_ok(client: W2VLAClient, engine: FakeEngine) -> None:
    chunk = client.act(make_obs(engine))
    assert chunk.actions.shape == (engine.metadata.action_horizon, engine.metadata.action_dim)
    assert np.isfinite(chunk.actions).all()


def test_grpc_over_tls_with_a_self_signed_certificate(cert):
    engine = FakeEngine()
    h = serve_grpc(engine, "127.0.0.1", 0, tls=cert)
    try:
        assert h.tls
        with W2VLAClient(h.address, tls=cert.cert, timeout_s=10) as c:
            _act_ok(c, engine)
        with W2VLAClient(f"localhost:{h.port}", tls=cert.cert, timeout_s=10, grpc_stream=False) as c:
            _act_ok(c, engine)  # the name in the certificate, unary calls
        with (
            W2VLAClient(h.address, timeout_s=2, reconnect=False) as plain,
            pytest.raises((errors.ServerUnavailableError, errors.DeadlineExceededError)),
        ):
            plain.metadata  # noqa: B018 - a plaintext client does not get through
    finally:
        h.stop(1)


def test_https_with_a_self_signed_certificate(cert):
    httpx = pytest.importorskip("httpx")
    from w2vla_server.transports.http_app import serve_http

    engine = FakeEngine()
    h = serve_http(engine, "127.0.0.1", 0, tls=cert)
    try:
        assert h.url.startswith("https://")
        with W2VLAClient(h.url, tls=cert.cert, timeout_s=10) as c:
            assert c.transport_name == "http"
            _act_ok(c, engine)
        with httpx.Client(base_url=h.url, verify=ssl.create_default_context(cafile=cert.cert), trust_env=False) as c:
            assert c.get("/healthz").status_code == 200
        # an https:// URL turns TLS on; without the CA it must fail verification (self-signed), not fall back
        with (
            W2VLAClient(h.url, timeout_s=2, reconnect=False) as unverified,
            pytest.raises(errors.W2VLAError),
        ):
            unverified.metadata  # noqa: B018
        status = None
        with (
            httpx.Client(base_url=f"http://127.0.0.1:{h.port}", trust_env=False, timeout=5) as c,
            contextlib.suppress(httpx.HTTPError),  # plaintext to a TLS port: a 400 or a dropped connection
        ):
            status = c.get("/healthz").status_code
        assert status != 200
    finally:
        h.stop(2)


def test_openpi_and_starvla_over_wss(cert):
    pytest.importorskip("websockets")
    from websockets.sync.client import connect

    from w2vla_server.transports.openpi_ws import serve_openpi, unpackb
    from w2vla_server.transports.starvla_ws import serve_starvla

    ctx = ssl.create_default_context(cafile=cert.cert)
    engine = FakeEngine()
    for serve in (serve_openpi, serve_starvla):
        h = serve(engine, "127.0.0.1", 0, tls=cert)
        try:
            assert h.url.startswith("wss://")
            with connect(h.url, ssl=ctx, open_timeout=10, proxy=None, compression=None) as ws:
                hello = unpackb(ws.recv(timeout=10))
                assert isinstance(hello, dict) and hello
        finally:
            h.stop(2)


def test_unreadable_or_mismatched_files_name_the_flag(cert, tmp_path):
    with pytest.raises(OSError, match="--tls-key: cannot read"):
        TLSFiles(cert.cert, str(tmp_path / "missing.key")).read()
    junk = tmp_path / "junk.pem"
    junk.write_text("not a certificate\n")
    with pytest.raises(OSError, match="--tls-cert/--tls-key: .* are not a PEM certificate"):
        TLSFiles(str(junk), cert.key).ssl_context()


@pytest.mark.parametrize("port", ["openpi_port", "starvla_port", "grpc_port"])
def test_bad_files_stop_start_up_in_one_line_naming_the_flags(cert, tmp_path, port):
    """The websocket ports loaded the certificate in their server thread, so bad files surfaced as a RuntimeError
    ("did not start") that w2vla-serve printed as a traceback, and gRPC said "cannot listen on" the port.
    start_transports checks the files once, before any transport starts: a TransportError (w2vla-serve: exit 2,
    one line) naming --tls-cert/--tls-key."""
    from w2vla_server.config import ServerConfig
    from w2vla_server.launch import TransportError, start_transports

    junk = tmp_path / "junk.pem"
    junk.write_text("not a certificate\n")
    ports = {"grpc_port": None, "http_port": None, port: 0}
    cfg = ServerConfig(host="127.0.0.1", tls_cert=str(junk), tls_key=cert.key, **ports)
    with pytest.raises(TransportError, match=r"--tls-cert/--tls-key: .* are not a PEM certificate"):
        start_transports(FakeEngine(), cfg)


def test_tls_files_are_checked_before_the_model_and_an_encrypted_key_never_prompts(cert, tmp_path, capsys):
    """A mistyped --tls-key was reported only after the model had loaded (minutes for the 4B preset), and an
    encrypted key made Python prompt for a passphrase on the server's terminal."""
    from w2vla_server import cli

    enc = tmp_path / "encrypted.key"
    subprocess.run(
        ["openssl", "pkey", "-in", cert.key, "-aes256", "-passout", "pass:secret", "-out", str(enc)],
        check=True,
        capture_output=True,
        timeout=60,
    )
    with pytest.raises(OSError, match="--tls-key: .* is encrypted; expected an unencrypted PEM key"):
        TLSFiles(cert.cert, str(enc)).ssl_context()
    argv = ["--ckpt", str(tmp_path / "no-such-checkpoint"), "--no-http", "--grpc-port", "0"]
    assert cli.main(argv + ["--tls-cert", cert.cert, "--tls-key", str(tmp_path / "missing.key")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--tls-key: cannot read" in err[0]  # not the checkpoint's error: nothing was loaded


def test_ray_refuses_tls_it_would_serve_in_clear(cert, capsys):
    pytest.importorskip("ray")
    from w2vla_server.args import build_parser, config_from_args
    from w2vla_server.scale.ray_serve import serve_from_cli

    args = build_parser().parse_args(["--ray", "--tls-cert", cert.cert, "--tls-key", cert.key])
    assert serve_from_cli(args, config_from_args(args)) == 2
    assert "--tls-cert/--tls-key are not supported with --ray" in capsys.readouterr().err
