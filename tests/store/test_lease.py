"""The store lease (conditional writes) and the S3 settings (environment, profiles, options, redaction)."""

import json
import threading
import time

import pytest

from piv3etl.errors import ConfigError, LeaseLostError, StorageAccessError, StoreLockedError
from piv3etl.store.credentials import parse_storage_options, redact, resolve_s3
from piv3etl.store.location import as_location
from piv3etl.store.lock import LEASE_NAME, StoreLease


@pytest.fixture(params=["local", pytest.param("s3", marks=pytest.mark.slow)])  # s3: a moto server
def store(request, tmp_path):
    if request.param == "local":
        return as_location(tmp_path / "store")
    s3 = request.getfixturevalue("s3")
    return as_location(f"s3://{s3.bucket('lease')}/store")


def test_of_two_runs_starting_at_once_one_gets_the_lease(store):
    leases = [StoreLease(store, f"run-{i}") for i in range(2)]
    outcome = {}
    barrier = threading.Barrier(2)

    def take(lease):
        barrier.wait()
        try:
            lease.acquire()
            outcome[lease.run_id] = "held"
        except StoreLockedError as exc:
            outcome[lease.run_id] = str(exc)

    threads = [threading.Thread(target=take, args=(lease,)) for lease in leases]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    held = [r for r, o in outcome.items() if o == "held"]
    assert len(held) == 1
    refused = next(o for r, o in outcome.items() if r not in held)
    assert f"in use by run {held[0]}" in refused and "--wait" in refused
    next(lease for lease in leases if lease.run_id == held[0]).release()
    assert not (store / LEASE_NAME).exists()


def test_a_waiting_run_gets_the_lease_when_the_holder_releases(store):
    first = StoreLease(store, "first")
    first.acquire()
    threading.Timer(0.5, first.release).start()
    second = StoreLease(store, "second", wait_s=10, poll_s=0.1)
    t0 = time.monotonic()
    second.acquire()
    assert 0.3 < time.monotonic() - t0 < 10
    assert json.loads((store / LEASE_NAME).read_bytes())["run_id"] == "second"
    second.release()


def test_an_expired_lease_of_another_host_is_taken_over_a_live_one_is_not(store):
    lease_obj = store / LEASE_NAME
    lease_obj.write_bytes(
        json.dumps({"host": "elsewhere", "pid": 1, "run_id": "old", "expires": time.time() + 60}).encode()
    )
    with pytest.raises(StoreLockedError, match="run old"):
        StoreLease(store, "new").acquire()
    lease_obj.write_bytes(
        json.dumps({"host": "elsewhere", "pid": 1, "run_id": "old", "expires": time.time() - 1}).encode()
    )
    with StoreLease(store, "new"):
        assert json.loads(lease_obj.read_bytes())["run_id"] == "new"


def test_a_lease_of_a_dead_process_on_this_host_is_taken_over_at_once(store):
    import socket
    import subprocess
    import sys

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    (store / LEASE_NAME).write_bytes(
        json.dumps(
            {"host": socket.gethostname(), "pid": int(dead.stdout), "run_id": "killed", "expires": time.time() + 600}
        ).encode()
    )
    with StoreLease(store, "next"):
        assert json.loads((store / LEASE_NAME).read_bytes())["run_id"] == "next"


def test_renewal_extends_the_lease_and_a_stalled_run_loses_it(store):
    slow = StoreLease(store, "slow", ttl_s=0.6)
    slow.acquire()
    first_expiry = json.loads((store / LEASE_NAME).read_bytes())["expires"]
    time.sleep(0.5)
    assert json.loads((store / LEASE_NAME).read_bytes())["expires"] > first_expiry  # renewed every ttl/3
    slow._stop.set()  # the run stalls: no renewal
    slow._renewer.join()
    time.sleep(0.8)
    other = StoreLease(store, "other")
    other.acquire()  # expired: taken over
    slow.renew()
    with pytest.raises(LeaseLostError, match="lost its lease to run other"):
        slow.check()
    slow.release()  # does not remove the new holder's lease
    assert json.loads((store / LEASE_NAME).read_bytes())["run_id"] == "other"
    other.release()


def test_storage_options_are_parsed_strictly():
    assert parse_storage_options(["AWS_ENDPOINT_URL=http://h:1", "region=eu-west-1", "key=k", "secret=s"]) == {
        "endpoint_url": "http://h:1",
        "region": "eu-west-1",
        "access_key_id": "k",
        "secret_access_key": "s",
    }
    with pytest.raises(ConfigError, match="endpoint_urll"):
        parse_storage_options(["endpoint_urll=http://typo"])
    with pytest.raises(ConfigError, match="KEY=VALUE"):
        parse_storage_options(["region"])
    with pytest.raises(ConfigError, match="array_client"):
        parse_storage_options(["array_client=gcsfs"])


def test_settings_come_from_a_profile_and_never_show_their_secrets(tmp_path, monkeypatch):
    creds = tmp_path / "credentials"
    creds.write_text("[lab]\naws_access_key_id = AKIAPROFILEKEY000001\naws_secret_access_key = prof-secret-77\n")
    config = tmp_path / "config"
    config.write_text("[profile lab]\nregion = eu-central-1\n")
    for var in ("AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY", "AWS_REGION", "AWS_DEFAULT_REGION"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("AWS_SHARED_CREDENTIALS_FILE", str(creds))
    monkeypatch.setenv("AWS_CONFIG_FILE", str(config))
    monkeypatch.setenv("AWS_PROFILE", "lab")
    settings = resolve_s3({}, "s3://b/p")
    assert (settings.access_key_id, settings.secret_access_key, settings.region) == (
        "AKIAPROFILEKEY000001",
        "prof-secret-77",
        "eu-central-1",
    )
    assert "prof-secret-77" not in repr(settings) and "AKIAPROFILEKEY000001" not in repr(settings)
    text = f"failed with secret_access_key=prof-secret-77 for {settings.access_key_id}"
    cleaned = redact(text, settings.secrets())
    assert "prof-secret-77" not in cleaned and "AKIAPROFILEKEY000001" not in cleaned
    assert resolve_s3({"region": "us-west-2", "profile": "lab"}, "s3://b").region == "us-west-2"
    with pytest.raises(StorageAccessError, match="profile 'nope' not found"):
        resolve_s3({"profile": "nope"}, "s3://b/p")
