"""NVS flows: train variants (one task each) and evaluate runs; all work is in ``piv3etl.nvs``.

Variants are trained one after another in the flow's process: each already uses every core through torch's
threads, so running two at once on one machine would only make both slower.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from flows._env import configure_prefect_env

configure_prefect_env()  # before the first `import prefect`

# ruff: noqa: E402
from prefect import flow, get_run_logger, task
from prefect.artifacts import create_markdown_artifact
from prefect.cache_policies import NO_CACHE

from flows._server import prefect_api
from piv3etl.config import NVSConfig
from piv3etl.nvs.evaluate import evaluate, markdown_table
from piv3etl.nvs.train import train


@task(name="nvs-train", cache_policy=NO_CACHE, task_run_name="train-{variant}")
def train_task(
    run_dir: str, source: dict[str, Any], config: dict[str, Any], variant: str, steps: int
) -> dict[str, Any]:
    return train(run_dir, source, NVSConfig.from_dict({**config, "variant": variant}), steps)


@task(name="nvs-eval", cache_policy=NO_CACHE)
def eval_task(runs: list[str], out_dir: str, source: dict[str, Any] | None) -> list[dict[str, Any]]:
    return evaluate(runs, out_dir, source)


@flow(name="piv3etl-nvs-train")
def nvs_train_flow(
    source: dict[str, Any], out_root: str, variants: list[str], steps: int, config: dict[str, Any] | None = None
) -> list[dict[str, Any]]:
    """Train every variant into ``out_root/<variant>`` (resuming), then evaluate them together."""
    results = [train_task(str(Path(out_root) / v), source, config or {}, v, steps) for v in variants]
    rows = nvs_eval_flow([r["run"] for r in results], str(Path(out_root) / "eval"), source)
    get_run_logger().info("trained %s", ", ".join(variants))
    return rows


@flow(name="piv3etl-nvs-eval")
def nvs_eval_flow(runs: list[str], out_dir: str, source: dict[str, Any] | None = None) -> list[dict[str, Any]]:
    rows = eval_task(runs, out_dir, source)
    create_markdown_artifact(markdown=markdown_table(rows), key="nvs-eval", description="NVS evaluation")
    return rows


def run_nvs_eval(runs: list[str | Path], out_dir: str | Path, source: dict[str, Any] | None = None):
    with prefect_api():
        return nvs_eval_flow([str(r) for r in runs], str(out_dir), source)


def run_nvs_train(
    source: dict[str, Any], out_root: str | Path, variants: list[str], steps: int, config: dict[str, Any] | None = None
):
    with prefect_api():
        return nvs_train_flow(source, str(out_root), variants, steps, config)
