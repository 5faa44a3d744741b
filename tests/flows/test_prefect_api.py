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
