"""Records shared by every job: run ids, UTC clock, safe names and ``failures`` rows."""

from __future__ import annotations

import re
import uuid
from datetime import UTC, datetime
from typing import Any

from piv3etl.errors import describe


def utcnow() -> datetime:
    return datetime.now(UTC)


def new_run_id() -> str:
    return utcnow().strftime("%Y%m%dT%H%M%SZ") + "-" + uuid.uuid4().hex[:8]


def safe_name(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]", "_", text)[:120] or "_"


def failure_row(
    path: str, sha256: str | None, stage: str, exc: BaseException, key: str | None, run_id: str
) -> dict[str, Any]:
    error_type, message = describe(exc)
    return {
        "path": path,
        "sha256": sha256,
        "stage": stage,
        "error_type": error_type,
        "message": message,
        "cache_key": key,
        "run_id": run_id,
        "failed_at": utcnow(),
    }
