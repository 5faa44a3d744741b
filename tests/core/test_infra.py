"""infra/ files stay true to the code they describe."""

import inspect
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[2]


def test_worker_config_file_matches_the_code():
    from flows._env import WORKER_DASK_CONFIG, WORKER_ENV

    doc = yaml.safe_load((REPO / "infra/dask/piv3etl-worker.yaml").read_text())
    assert doc["distributed"]["nanny"]["pre-spawn-environ"] == WORKER_ENV
    assert doc["distributed"]["worker"] == WORKER_DASK_CONFIG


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
