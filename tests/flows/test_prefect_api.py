"""The Prefect API a run reports to: the environment first, else the active Prefect profile (what
``prefect config set PREFECT_API_URL=…`` writes) — a URL set there used to be ignored."""

import os
import subprocess
import sys

import pytest

CHILD = "from flows._server import configured_api_url; print(configured_api_url())"


def _configured(env):
    clean = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_API")}
    proc = subprocess.run(
        [sys.executable, "-c", CHILD], capture_output=True, text=True, env={**clean, **env}, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    return proc.stdout.strip()


@pytest.mark.slow
def test_api_url_from_the_profile_and_from_the_environment(tmp_path):
    home = tmp_path / "prefect-home"
    home.mkdir()
    (home / "profiles.toml").write_text(
        'active = "lab"\n\n[profiles.lab]\nPREFECT_API_URL = "http://prefect.lab:4200/api"\n'
    )
    env = {"PREFECT_HOME": str(home), "PREFECT_PROFILES_PATH": str(home / "profiles.toml")}
    assert _configured(env) == "http://prefect.lab:4200/api"
    assert _configured({**env, "PREFECT_API_URL": "http://other:4200/api"}) == "http://other:4200/api"
    (home / "profiles.toml").write_text('active = "lab"\n\n[profiles.lab]\n')
    assert _configured(env) == "None"  # nothing configured: a temporary local server is started instead


@pytest.mark.parametrize("scheme", ["http", "https"])
def test_a_plain_http_api_gets_the_one_certificate_file_and_the_environment_is_restored(monkeypatch, scheme):
    """Prefect builds an SSL context for every client; for a plain-http API it is built from one certificate
    (26 ms of CPU per client otherwise). An https API keeps the user's settings."""
    import ssl

    from prefect.settings import PREFECT_API_SSL_CERT_FILE

    from flows._server import PLAIN_HTTP_CA, prefect_api

    url = f"{scheme}://127.0.0.1:4200/api"
    monkeypatch.setenv("PREFECT_API_URL", url)
    monkeypatch.setenv("PREFECT_API_SSL_CERT_FILE", "/users/own/bundle.pem")
    with prefect_api() as used:
        assert used == url
        if scheme == "http":
            assert os.environ["PREFECT_API_SSL_CERT_FILE"] == str(PLAIN_HTTP_CA) == PREFECT_API_SSL_CERT_FILE.value()
            context = ssl.create_default_context(cafile=PREFECT_API_SSL_CERT_FILE.value())
            assert context.cert_store_stats()["x509_ca"] == 1
        else:
            assert os.environ["PREFECT_API_SSL_CERT_FILE"] == "/users/own/bundle.pem"
    assert os.environ["PREFECT_API_SSL_CERT_FILE"] == "/users/own/bundle.pem"
    assert os.environ["PREFECT_API_URL"] == url


TEMPORARY_SERVER_CHILD = """
import json, os, sys, urllib.request
import psutil
from flows._env import configure_prefect_env
configure_prefect_env()
from prefect import flow
from flows._server import prefect_api

@flow
def answer():
    return 42

with prefect_api() as url:
    server = psutil.Process().children()
    direct = urllib.request.build_opener(urllib.request.ProxyHandler({}))
    with direct.open(url + "/health", timeout=10) as response:
        health = response.status
    seen = {"url": url, "health": health, "answer": answer(), "env_url": os.environ.get("PREFECT_API_URL"),
            "server_imported": "prefect.server.api.server" in sys.modules}
seen["server_left"] = [p.pid for p in server if p.is_running() and p.status() != psutil.STATUS_ZOMBIE]
seen["env_url_after"] = os.environ.get("PREFECT_API_URL")
print(json.dumps(seen))
"""


@pytest.mark.slow
def test_with_nothing_configured_a_temporary_server_is_started_and_stopped_without_its_code_in_this_process(tmp_path):
    """The temporary server runs in a child process; this process never imports Prefect's server package (3.3 s of
    CPU here), a flow reports to the child, and the child is gone afterwards, the environment as it was."""
    import json

    clean = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_API")}
    env = {**clean, "PREFECT_HOME": str(tmp_path / "home"), "PREFECT_LOGGING_LEVEL": "WARNING"}
    proc = subprocess.run(
        [sys.executable, "-c", TEMPORARY_SERVER_CHILD], capture_output=True, text=True, env=env, timeout=300
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    seen = json.loads(proc.stdout.splitlines()[-1])
    assert seen["url"].startswith("http://127.0.0.1:") and seen["url"].endswith("/api")
    assert seen["env_url"] == seen["url"], "local Dask workers inherit the URL from the environment"
    assert (seen["health"], seen["answer"]) == (200, 42)
    assert seen["server_imported"] is False
    assert seen["server_left"] == [] and seen["env_url_after"] is None
    assert (tmp_path / "home" / "prefect.db").exists(), "the server kept its database in the run's Prefect home"


# Stands in for the server: it serves /api/health on the socket it inherited, once the file argv[3] exists.
_SERVES_WHEN_TOLD = """
import http.server, os, socket, sys, time
while not os.path.exists(sys.argv[3]):
    time.sleep(0.02)
class Health(http.server.BaseHTTPRequestHandler):
    def do_GET(self):
        self.send_response(200 if self.path == "/api/health" else 404)
        self.end_headers()
    def log_message(self, *args):
        pass
server = http.server.HTTPServer(("127.0.0.1", 0), Health, bind_and_activate=False)
server.socket = socket.socket(fileno=int(sys.argv[1]))
server.serve_forever()
"""


@pytest.fixture
def no_api_configured(monkeypatch):
    from prefect.settings import PREFECT_API_URL, temporary_settings

    monkeypatch.delenv("PREFECT_API_URL", raising=False)
    monkeypatch.setenv("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "60")
    with temporary_settings(restore_defaults={PREFECT_API_URL}):
        yield


def test_the_run_goes_on_while_the_temporary_server_starts_on_a_port_held_from_the_start(
    monkeypatch, tmp_path, no_api_configured
):
    """``prefect_api_starting`` yields before the server answers (here it cannot answer before the block tells it
    to), with the URL already in the environment for the workers, and the port already held: no other process can
    take it in between. ``ready()`` then returns once the server answers."""
    import socket

    from flows import _server

    go = tmp_path / "go"
    monkeypatch.setattr(
        _server, "_server_command", lambda site, fd: [sys.executable, "-c", _SERVES_WHEN_TOLD, str(fd), site, str(go)]
    )
    with _server.prefect_api_starting() as ready:
        url = os.environ["PREFECT_API_URL"]
        port = int(url.split(":")[2].split("/")[0])
        with socket.socket() as other, pytest.raises(OSError):
            other.bind(("127.0.0.1", port))
        go.touch()
        assert ready() == url == f"http://127.0.0.1:{port}/api"
    assert "PREFECT_API_URL" not in os.environ


def test_a_temporary_server_that_exits_at_start_up_is_reported_with_its_exit_code(monkeypatch, no_api_configured):
    from flows import _server

    monkeypatch.setattr(_server, "_server_command", lambda site, fd: [sys.executable, "-c", "raise SystemExit(3)"])
    with pytest.raises(RuntimeError, match=r"exited at start-up \(exit code 3\)"), _server.prefect_api():
        pass
