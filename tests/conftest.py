"""Shared fixtures: an isolated Prefect home, the sample capture, and the read-only corpus."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

# Before anything imports prefect: a private Prefect home and no telemetry.
_PREFECT_HOME = Path(tempfile.mkdtemp(prefix="piv3etl-test-prefect-"))
os.environ["PREFECT_HOME"] = str(_PREFECT_HOME)
os.environ["PREFECT_SERVER_ANALYTICS_ENABLED"] = "false"
os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")
os.environ.setdefault("DASK_LOGGING__DISTRIBUTED", "error")
os.environ.pop("PREFECT_API_URL", None)
# A private config home, so no test or docs block touches the user's, and Rerun's usage analytics switched off in
# it before any `rerun` command runs (piv3etl view's viewer; docs/view.md says how users do the same).
os.environ["XDG_CONFIG_HOME"] = str(_PREFECT_HOME / "config")
_RERUN = Path(sys.executable).with_name("rerun")
if _RERUN.exists():
    subprocess.run([str(_RERUN), "analytics", "disable"], capture_output=True, check=True)

REPO = Path(__file__).resolve().parents[1]
CORPUS = Path(os.environ.get("PIV3ETL_CORPUS", REPO.parent / "shared" / "corpus"))


# Fixtures that ingest a whole capture: a test that uses one is `slow` (not in `make test-fast`) by that alone.
INGESTING_FIXTURES = {"small_store", "lived_store", "s3", "s3_demo"}


# make test runs two pytest-xdist workers, one test module at a time each (--dist loadfile, so a module's fixtures
# are built once). Modules are handed out in collection order: the longest go first, or one of them started last
# would run alone at the end (longest-processing-time-first; per-module seconds from a --durations=0 run, 2026-12-17).
LONGEST_FIRST = (
    "tests/flows/test_object_store.py",  # ~740 s on a shared 2-core machine (before its S3 requests were cut)
    "tests/flows/test_ingest_flow.py",
    "tests/flows/test_crash_safety.py",
    "tests/bench/test_smoke.py",
    "tests/flows/test_stats_flow.py",
    "tests/ingest/test_pipeline.py",
    "tests/ingest/test_align_end_to_end.py",
    "tests/view/test_view.py",
    "tests/flows/test_deployment.py",
    "tests/store/test_migrate.py",
    "tests/store/test_delta_manifests.py",
    "tests/register/test_register.py",
    "tests/export/test_export.py",
    "tests/flows/test_fuzz.py",  # ~70 s; everything after it is shorter
)


def pytest_collection_modifyitems(items):
    for item in items:
        if INGESTING_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.slow)
    rank = {path: i for i, path in enumerate(LONGEST_FIRST)}

    def weight(item) -> int:
        return rank.get(Path(str(item.path)).relative_to(REPO).as_posix(), len(rank))

    items.sort(key=weight)  # stable: within a module, and among the rest, the collection order stays


def pytest_sessionfinish(session, exitstatus):
    shutil.rmtree(_PREFECT_HOME, ignore_errors=True)


# Under pytest-xdist the controller starts the one Prefect server its workers share, before it starts them (they
# inherit this variable). A server per worker cost 11 s of CPU to start and 2–3 % of a core while idle, each.
SHARED_PREFECT_API = "PIV3ETL_TESTS_PREFECT_API_URL"


def pytest_configure(config):
    if hasattr(config, "workerinput") or not getattr(config.option, "numprocesses", None):
        return  # a worker (the controller's server is in its environment), or no workers at all
    from tests.services import prefect_server

    home = Path(tempfile.mkdtemp(prefix="piv3etl-test-prefect-server-"))
    server = prefect_server(home)
    os.environ[SHARED_PREFECT_API] = server.__enter__()

    def stop() -> None:
        server.__exit__(None, None, None)
        os.environ.pop(SHARED_PREFECT_API, None)
        shutil.rmtree(home, ignore_errors=True)

    config.add_cleanup(stop)


@pytest.fixture(scope="session", autouse=True)
def prefect_api_url(request, tmp_path_factory):
    """One real Prefect server per test process, for every flow the tests run: in this process, in CLI
    subprocesses and on Dask workers (all read ``PREFECT_API_URL``). Without it each Dask run would start a
    temporary server of its own, 10–20 s of CPU and more of wall time each. Users get that temporary server when
    nothing is configured: ``make demo`` (run by .ci/run) takes that path, as does the one test that unsets the
    URL. Not started for a session without flows or slow tests (``make test-fast``); under pytest-xdist the
    workers share the controller's (``pytest_configure``)."""
    wanted = ("flow", "slow")
    if not any(item.get_closest_marker(m) for item in request.session.items for m in wanted):
        yield None
        return
    shared = os.environ.get(SHARED_PREFECT_API)
    if shared:
        yield from _using_prefect_api(shared)
        return
    from tests.services import prefect_server

    with prefect_server(tmp_path_factory.mktemp("prefect-server")) as url:
        yield from _using_prefect_api(url)


def _using_prefect_api(url: str):
    from prefect.settings import PREFECT_API_URL, temporary_settings

    os.environ["PREFECT_API_URL"] = url  # inherited by Dask workers and CLI subprocesses
    try:
        with temporary_settings({PREFECT_API_URL: url}):
            yield url
    finally:
        os.environ.pop("PREFECT_API_URL", None)


@pytest.fixture(scope="session")
def corpus() -> Path:
    if not (CORPUS / "MANIFEST.md").exists():
        pytest.skip(f"real-sample corpus not found at {CORPUS} (set PIV3ETL_CORPUS); corpus tests need it")
    return CORPUS


@pytest.fixture(scope="session")
def sample_capture(tmp_path_factory) -> tuple[Path, dict]:
    """The default sample capture (6 scenes, seed 0) and its ground truth; read-only for tests."""
    from piv3etl.sample import make_sample

    out = tmp_path_factory.mktemp("sample")
    truth = make_sample(out, scenes=6, seed=0)
    return out, truth


@pytest.fixture
def sample_copy(sample_capture, tmp_path) -> tuple[Path, dict]:
    """A private, writable copy of the sample capture."""
    src, truth = sample_capture
    dst = tmp_path / "capture"
    shutil.copytree(src, dst)
    return dst, truth


SMALL_INGEST = {"align": {"min_clip_s": None, "max_clip_s": None}}  # the sample's clips are 8 s


@pytest.fixture(scope="session")
def small_capture(tmp_path_factory) -> Path:
    """One photo scene, one video set (Canon, P20, ZED) and one ZED pair (seed 3): the smallest capture with every
    table; bit-for-bit the capture of ``tests/fixtures/layout1``. Read-only for tests."""
    from piv3etl.sample import make_sample

    out = tmp_path_factory.mktemp("small") / "capture"
    make_sample(out, scenes=1, seed=3, video_sets=1, zed_pairs=1)
    return out


@pytest.fixture(scope="session")
def small_store(small_capture, tmp_path_factory) -> Path:
    """``small_capture`` ingested once in process (read-only: copy it with ``shutil.copytree`` to change it)."""
    from piv3etl.config import IngestConfig
    from piv3etl.ingest.run import ingest_in_process

    store = tmp_path_factory.mktemp("small-store") / "store"
    ingest_in_process(small_capture, store, IngestConfig.from_dict(SMALL_INGEST))
    return store


@pytest.fixture(scope="session")
def s3(tmp_path_factory):
    """A moto S3 server for the session, with the standard AWS variables pointing at it (so piv3etl, subprocesses
    and Dask workers find it as they would find AWS or MinIO)."""
    from flows._env import environment_restored
    from tests.s3 import S3Server
    from tests.services import moto_server

    with moto_server(tmp_path_factory.mktemp("moto")) as endpoint:
        server = S3Server(endpoint)
        with environment_restored((*server.env, "AWS_PROFILE")):
            os.environ.pop("AWS_PROFILE", None)
            os.environ.update(server.env)
            yield server
