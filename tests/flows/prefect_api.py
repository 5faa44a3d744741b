"""What one run left on the Prefect server, read by that run's id.

The flow tests share one server for the whole session, so late in the suite it holds hundreds of flow runs and
thousands of task runs, and the API answers one page (200 rows by default) per call. Reading "all task runs" and
filtering here therefore misses the newest ones once the suite is far enough along; every read below asks the
server for exactly the rows of one run, page by page."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from typing import Any

PAGE = 200


async def _pages(read, **kwargs) -> AsyncIterator[list[Any]]:
    """The rows ``read`` returns, one page at a time, until a page comes back short."""
    offset = 0
    while True:
        page = await read(limit=PAGE, offset=offset, **kwargs)
        yield page
        if len(page) < PAGE:
            return
        offset += PAGE


async def _all(read, **kwargs) -> list[Any]:
    return [row async for page in _pages(read, **kwargs) for row in page]


def flow_run_and_tasks(run_id: str) -> tuple[Any | None, list[Any]]:
    """The flow run whose ``run_id`` parameter is ``run_id`` (newest first, so a run of this test is found in
    the first page) and all of its task runs; ``(None, [])`` while the server has not recorded it."""
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import FlowRunFilter, FlowRunFilterId
    from prefect.client.schemas.sorting import FlowRunSort

    async def read():
        async with get_client() as client:
            ours = None
            async for flows in _pages(client.read_flow_runs, sort=FlowRunSort.EXPECTED_START_TIME_DESC):
                ours = next((f for f in flows if f.parameters.get("run_id") == run_id), None)
                if ours is not None:
                    break
            if ours is None:
                return None, []
            return ours, await _all(
                client.read_task_runs, flow_run_filter=FlowRunFilter(id=FlowRunFilterId(any_=[ours.id]))
            )

    return asyncio.run(read())


def flow_runs_of_deployment(deployment_id) -> list[Any]:
    """Every flow run (scheduled, running or finished) of one deployment."""
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import DeploymentFilter, DeploymentFilterId

    async def read():
        async with get_client() as client:
            return await _all(
                client.read_flow_runs, deployment_filter=DeploymentFilter(id=DeploymentFilterId(any_=[deployment_id]))
            )

    return asyncio.run(read())
