"""infra/ files stay true to the code they describe."""

import inspect
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[2]


def _leaves(doc: dict, prefix: str = "") -> set[str]:
    return {
        leaf
        for key, value in doc.items()
        for leaf in (_leaves(value, f"{prefix}{key}.") if isinstance(value, dict) else {f"{prefix}{key}"})
    }


def test_worker_config_file_matches_the_code():
    import dask

    from flows._env import DASK_SETTINGS, WORKER_ENV

    doc = yaml.safe_load((REPO / "infra/dask/piv3etl-worker.yaml").read_text())
    assert doc["distributed"]["nanny"]["pre-spawn-environ"] == WORKER_ENV
    assert {key: dask.config.get(key, None, config=doc) for key in DASK_SETTINGS} == DASK_SETTINGS
    assert _leaves(doc) == set(DASK_SETTINGS) | {f"distributed.nanny.pre-spawn-environ.{k}" for k in WORKER_ENV}


@pytest.mark.slow
def test_prefect_yaml_entrypoints_and_parameters_exist():
    import importlib

    doc = yaml.safe_load((REPO / "infra/prefect.yaml").read_text())
    for dep in doc["deployments"]:
        path, name = dep["entrypoint"].split(":")
        module = importlib.import_module(path.removesuffix(".py").replace("/", "."))
        fn = getattr(module, name).fn
        assert set(dep["parameters"]) <= set(inspect.signature(fn).parameters), dep["name"]
        for schedule in dep["schedules"]:
            from prefect.client.schemas.schedules import CronSchedule

            CronSchedule(cron=schedule["cron"], timezone=schedule["timezone"])
