"""deploy/healthcheck.py, the images' HEALTHCHECK: healthy only when the service answers (run as the images run it)."""

from __future__ import annotations

import http.server
import os
import sys
import threading
from pathlib import Path

import pytest

from arcoord.common.control import ControlServer

SCRIPT = Path(__file__).resolve().parents[2] / "deploy" / "healthcheck.py"


def check(deploy, *args: str, **env: str):
    environment = {k: v for k, v in os.environ.items() if not k.startswith("ARCOORD_")} | env
    return deploy.run([sys.executable, SCRIPT, *args], env=environment, timeout=20)


def test_grpc_check_follows_serving(deploy):
    server = ControlServer("decoder", "demo", "phone1", host="127.0.0.1", port=0)
    try:
        not_yet = check(deploy, "grpc", ARCOORD_GRPC_PORT=str(server.port))
        assert not_yet.returncode == 1 and "not healthy" in not_yet.stderr
        server.set_serving(True)
        assert check(deploy, "grpc", ARCOORD_GRPC_PORT=str(server.port)).returncode == 0
    finally:
        server.stop(0)
    gone = check(deploy, "grpc", ARCOORD_GRPC_PORT=str(server.port))
    assert gone.returncode == 1


def test_grpc_check_needs_a_fixed_port(deploy):
    result = check(deploy, "grpc", ARCOORD_GRPC_PORT="0")
    assert result.returncode == 1 and "ARCOORD_GRPC_PORT" in result.stderr


class _Handler(http.server.BaseHTTPRequestHandler):
    def do_GET(self):  # noqa: N802 (http.server's name)
        self.send_response(200 if self.path == "/healthz" else 503)
        self.end_headers()

    def log_message(self, *args):
        pass


@pytest.fixture
def http_server():
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield server.server_address[1]
    server.shutdown()
    server.server_close()
    thread.join()


def test_http_check(deploy, http_server):
    assert check(deploy, "http", "ARCOORD_HTTP_PORT", "/healthz", ARCOORD_HTTP_PORT=str(http_server)).returncode == 0
    failing = check(deploy, "http", "ARCOORD_HTTP_PORT", "/other", ARCOORD_HTTP_PORT=str(http_server))
    assert failing.returncode == 1 and "503" in failing.stderr
    unset = check(deploy, "http", "ARCOORD_HTTP_PORT", "/healthz")
    assert unset.returncode == 1 and "ARCOORD_HTTP_PORT is not set" in unset.stderr


def test_http_check_speaks_https_to_a_service_serving_tls(deploy, tmp_path):
    import ssl

    from arcoord.common.testpki import make_pki

    pki = make_pki(tmp_path, hosts=("gateway.example",))  # not 127.0.0.1: the check does not verify the name
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Handler)
    context = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    context.load_cert_chain(pki.cert_file, pki.key_file)
    server.socket = context.wrap_socket(server.socket, server_side=True)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    port = str(server.server_address[1])
    try:
        served = check(deploy, "http", "ARCOORD_HTTP_PORT", "/healthz", ARCOORD_HTTP_PORT=port,
                       ARCOORD_TLS_CERT=str(pki.cert_file))  # fmt: skip
        assert served.returncode == 0, served.stderr
        plain = check(deploy, "http", "ARCOORD_HTTP_PORT", "/healthz", ARCOORD_HTTP_PORT=port)
        assert plain.returncode == 1
    finally:
        server.shutdown()
        server.server_close()
        thread.join()


def test_usage_errors(deploy):
    result = check(deploy, "tcp")
    assert result.returncode == 1 and "usage" in result.stderr
