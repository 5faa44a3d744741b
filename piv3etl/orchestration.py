"""The command line's one door to the orchestration layer (``flows/``, Prefect on Dask).

The library never imports ``flows`` (an import contract in ``pyproject.toml``); the CLI, as the composition root,
starts flows through these functions alone. Each imports its flow module only when called, so ``piv3etl sql`` or
``piv3etl --help`` never pays for importing Prefect.
"""

from __future__ import annotations

from typing import Any


def ingest_on_dask(*args: Any, **kwargs: Any) -> Any:
    from flows.ingest import ingest_on_dask as run

    return run(*args, **kwargs)


def stats_on_dask(*args: Any, **kwargs: Any) -> Any:
    from flows.stats import stats_on_dask as run

    return run(*args, **kwargs)


def register_on_dask(*args: Any, **kwargs: Any) -> Any:
    from flows.register import register_on_dask as run

    return run(*args, **kwargs)


def serve_ingest(*args: Any, **kwargs: Any) -> Any:
    from flows.deploy import serve_ingest as run

    return run(*args, **kwargs)
