"""Prefect's settings round trip, once per run's settings instead of once per task run.

Prefect 3 ships the flow's whole settings model with every task it submits to Dask. The flow's process dumps it
(``SettingsContext.serialize``: every field, with secrets rendered) and the worker rebuilds it from that dump and
its own environment, dotenv and profile files (``SettingsContext(**dump)`` in ``prefect.context.hydrated_context``),
before any of the task's own work. Measured here with Prefect 3.9.4 (py-spy, 150 empty unit tasks on one local
worker): that round trip was 62 % of the flow process's CPU per task and 82 % of the worker's, about 45 ms and 60 ms
of a core for every task: a tenth of a second per raw photo. A run's settings do not change between its tasks, so:

- in the flow's process the dump is kept for the settings context it was made from and reused while the current
  context is that same object with that same settings object (Prefect replaces both, never edits them, when
  settings change: ``temporary_settings``, profiles);
- in a worker the rebuilt settings are kept by the dump's content and the worker's own ``PREFECT_*`` environment,
  the two inputs that differ between runs; a few distinct ones are kept (runs of different flows, or different
  servers, on one long-lived cluster).

Both are method wrappers installed by ``install()``, which ``flows.executor`` calls on import (workers import it
when they unpickle a unit task). They wrap Prefect's own methods rather than copy them, and install nothing on a
Prefect other than 3.x or whose ``SettingsContext`` has no ``settings`` field (the tests pin the behaviour of the
release this project was measured on: ``tests/flows/test_prefect_context.py``). With
``PIV3ETL_REUSE_PREFECT_SETTINGS=0`` in the environment of the flow's process and the workers, Prefect's own
methods stay in place (for a Prefect release that changes them, and for ``bench/orchestration_overhead.py``'s
comparison)."""

from __future__ import annotations

import copy
import functools
import hashlib
import json
import os
import threading
from collections import OrderedDict
from typing import Any

SWITCH = "PIV3ETL_REUSE_PREFECT_SETTINGS"
_KEPT = 8  # distinct settings kept per worker process
_lock = threading.Lock()
_rebuilt: OrderedDict[str, Any] = OrderedDict()
_installed: dict[str, Any] = {}


def install() -> bool:
    """Reuse the settings' dump in the flow's process and the rebuilt settings in workers. Idempotent; returns
    whether the wrappers are in place (False for a Prefect whose settings context is not the one measured, or
    with ``PIV3ETL_REUSE_PREFECT_SETTINGS=0``)."""
    import prefect
    from prefect.context import SettingsContext

    if _installed:
        return True
    if os.environ.get(SWITCH, "1") == "0":
        return False
    if not prefect.__version__.startswith("3.") or "settings" not in SettingsContext.model_fields:
        return False
    serialize, init = SettingsContext.serialize, SettingsContext.__init__
    _installed.update(serialize=serialize, init=init)
    SettingsContext.serialize = _dump_once(serialize)  # type: ignore[method-assign]
    SettingsContext.__init__ = _rebuild_once(init)  # type: ignore[method-assign]
    return True


def uninstall() -> None:
    """Put Prefect's own methods back (for tests that compare both ways)."""
    from prefect.context import SettingsContext

    if _installed:
        SettingsContext.serialize = _installed.pop("serialize")  # type: ignore[method-assign]
        SettingsContext.__init__ = _installed.pop("init")  # type: ignore[method-assign]
    with _lock:
        _rebuilt.clear()


def _dump_once(serialize):
    last: list[tuple[Any, Any, bool, dict[str, Any]]] = []

    @functools.wraps(serialize)
    def dump(self, include_secrets: bool = True) -> dict[str, Any]:
        if last:
            context, settings, secrets, kept = last[0]
            if context is self and settings is self.settings and secrets == include_secrets:
                return copy.deepcopy(kept)  # a copy (0.2 ms): no caller can change what the next one gets
        fresh = serialize(self, include_secrets=include_secrets)
        # Compared by identity above: held here, neither object can be freed and another take its place unseen.
        last[:] = [(self, self.settings, include_secrets, fresh)]
        return copy.deepcopy(fresh)

    return dump


def _rebuild_once(init):
    @functools.wraps(init)
    def build(self, **data: Any) -> None:
        dump = data.get("settings")
        if isinstance(dump, dict):
            data = {**data, "settings": _settings_for(dump)}
        init(self, **data)

    return build


def _settings_for(dump: dict[str, Any]) -> Any:
    """The settings model Prefect would build from ``dump`` here: fields not in the dump come from this process's
    environment (hence the ``PREFECT_*`` variables in the key) and its dotenv and profile files."""
    from prefect.settings import Settings

    env = sorted((k, v) for k, v in os.environ.items() if k.startswith("PREFECT_"))
    # Hashed: the key holds no secret from the dump (an API key) as plain text.
    key = hashlib.sha256(json.dumps([dump, env], sort_keys=True, default=str).encode()).hexdigest()
    with _lock:
        if key in _rebuilt:
            _rebuilt.move_to_end(key)
            return _rebuilt[key]
    settings = Settings(**dump)
    with _lock:
        _rebuilt[key] = settings
        while len(_rebuilt) > _KEPT:
            _rebuilt.popitem(last=False)
    return settings
