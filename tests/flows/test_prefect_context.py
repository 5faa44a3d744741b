"""Prefect's per-task settings dump and rebuild, reused (``flows._prefect_context``): what Prefect's own methods
give, never a stale value, in this process and on a real Dask worker."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
from prefect import flow
from prefect.context import SettingsContext
from prefect.settings import PREFECT_TASKS_DEFAULT_RETRIES, temporary_settings

import flows._prefect_context as reuse
from flows.executor import PrefectDaskExecutor, run_on_dask
from piv3etl.lifecycle import WorkUnit


@pytest.fixture
def prefect_own_and_ours():
    """Each test switches between Prefect's methods and ours; the process keeps ours afterwards, as
    ``flows.executor`` installed them."""
    assert reuse.install(), "the Prefect this project pins must get the reuse"
    yield
    reuse.install()


def _dump(ours: bool) -> dict:
    (reuse.install if ours else reuse.uninstall)()
    return SettingsContext.get().serialize()


def test_the_dump_is_made_once_per_settings_context_and_handed_out_as_copies():
    calls = []

    def serialize(context, include_secrets=True):
        calls.append(include_secrets)
        return {"settings": {"tasks": {"default_retries": len(calls)}}}

    dump = reuse._dump_once(serialize)
    context = SettingsContext.get()
    first = dump(context)
    first["settings"]["tasks"]["default_retries"] = 99  # a caller that edits its copy
    assert dump(context) == {"settings": {"tasks": {"default_retries": 1}}} and calls == [True]
    assert dump(context, include_secrets=False) and calls == [True, False]
    with temporary_settings({PREFECT_TASKS_DEFAULT_RETRIES: 7}):
        assert dump(SettingsContext.get())["settings"]["tasks"]["default_retries"] == 3


def test_the_dump_is_prefects_and_follows_a_settings_change(prefect_own_and_ours):
    own = _dump(ours=False)
    assert _dump(ours=True) == own == SettingsContext.get().serialize()
    with temporary_settings({PREFECT_TASKS_DEFAULT_RETRIES: 7}):
        changed = SettingsContext.get().serialize()
        assert changed["settings"]["tasks"]["default_retries"] == 7
        assert changed == _dump(ours=False)
    assert _dump(ours=True) == own


def test_the_rebuild_is_prefects_and_follows_the_environment(prefect_own_and_ours, monkeypatch):
    dump = _dump(ours=False)
    reuse.uninstall()
    own = SettingsContext(**dump).settings
    reuse.install()
    first, again = SettingsContext(**dump).settings, SettingsContext(**dump).settings
    assert first.model_dump() == own.model_dump() and again is first
    # A field the flow's process left unset comes from the worker's environment: a changed variable there is a
    # different rebuild, as Prefect's own would be.
    assert "default_retry_delay_seconds" not in dump["settings"].get("tasks", {})
    monkeypatch.setenv("PREFECT_TASKS_DEFAULT_RETRY_DELAY_SECONDS", "11")
    fresh = SettingsContext(**dump).settings
    assert fresh is not first and fresh.tasks.default_retry_delay_seconds == 11
    reuse.uninstall()
    assert SettingsContext(**dump).settings.model_dump() == fresh.model_dump()


@pytest.mark.parametrize(("switch", "installed"), [(None, "True"), ("0", "False"), ("1", "True")])
def test_the_environment_can_leave_prefects_methods_in_place(switch, installed):
    env = {k: v for k, v in os.environ.items() if k != reuse.SWITCH} | ({reuse.SWITCH: switch} if switch else {})
    code = "import flows.executor, flows._prefect_context as r; print(bool(r._installed))"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.split() == [installed]


class _SettingsOnTheWorker:
    """A job whose units report the settings their task run got on the worker."""

    kind = "probe"

    def run_unit(self, phase: str, unit: WorkUnit) -> dict:
        from prefect.settings import get_current_settings

        settings = get_current_settings()
        return {
            "retries": settings.tasks.default_retries,
            "settings": id(settings),
            "worker": os.getpid(),
            "reused": bool(reuse._installed),
        }


@flow(name="settings-probe")
def _probe_flow() -> dict[int, list[dict]]:
    executor, seen = PrefectDaskExecutor(), {}
    units = [WorkUnit(f"probe-{i}", i) for i in range(4)]
    for retries in (0, 1):  # (the unit task sets its own retries: the default is only carried, never used)
        with temporary_settings({PREFECT_TASKS_DEFAULT_RETRIES: retries}):
            seen[retries] = [result for _, result in executor.map(_SettingsOnTheWorker(), "probe", units)]
    return seen


@pytest.mark.slow  # a real local cluster and the session's Prefect server
def test_a_worker_rebuilds_each_runs_settings_once_and_sees_each_change(prefect_api_url):
    seen = run_on_dask(_probe_flow, 1, None)
    for retries, results in seen.items():
        assert [r["retries"] for r in results] == [retries] * 4, "every task run got the settings it was sent"
        assert all(r["reused"] for r in results), "the worker imported flows.executor, which installs the reuse"
        assert len({r["settings"] for r in results}) == 1, "one rebuild for the four task runs"
    assert len({r["worker"] for results in seen.values() for r in results}) == 1
    assert seen[0][0]["settings"] != seen[1][0]["settings"], "a changed setting is a new rebuild"
