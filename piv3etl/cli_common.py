"""What every ``piv3etl`` command shares: the two consoles, exit codes and how errors become one line."""

from __future__ import annotations

import contextlib
import os
from typing import Iterator

import typer
from rich.console import Console

from piv3etl.errors import Piv3Error

console = Console(stderr=True)
out = Console()

EXIT_FAILED_INPUTS = 3
EXIT_LOCKED = 4


def _fail(message: str, code: int = 1) -> None:
    console.print(f"[bold red]error:[/] {message}")
    raise typer.Exit(code)


def _quiet_orchestration(verbose: bool) -> None:
    """Prefect and Dask log only warnings and errors unless ``--verbose``; a failed flow or task is reported by
    the command as one line (``_reported``), so their engines' tracebacks are not printed as well."""
    if not verbose:
        os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")
        # Worker heartbeats racing the scheduler at cluster shutdown log benign tracebacks at WARNING.
        os.environ.setdefault("DASK_LOGGING__DISTRIBUTED", "error")
        # A failed flow or task is reported by the command as one line (``_reported``); the engines' own
        # tracebacks stay off the console — in this process and in the Dask workers it spawns, which inherit
        # the environment — and still reach the Prefect server, whose API handler is not affected.
        os.environ.setdefault("PREFECT_LOGGING_HANDLERS_CONSOLE_LEVEL", "CRITICAL")


@contextlib.contextmanager
def _reported(what: str, verbose: bool) -> Iterator[None]:
    """Known failures become one line and their exit code; anything else too, without a traceback unless
    ``--verbose``."""
    from piv3etl.store.lock import StoreLockedError

    try:
        yield
    except typer.Exit:
        raise
    except StoreLockedError as exc:
        _fail(str(exc), EXIT_LOCKED)
    except Piv3Error as exc:
        _fail(str(exc))
    except Exception as exc:
        if verbose:
            raise
        _fail(f"{what} stopped by an internal error: {type(exc).__name__}: {exc} (rerun with --verbose)")


STORAGE_OPTION_HELP = ("S3 setting KEY=VALUE (endpoint_url, region, profile, access_key_id, secret_access_key, "
                       "session_token, allow_http, array_client); repeatable. Default: the AWS environment/profile.")


def storage_options_param():
    return typer.Option([], "--storage-option", metavar="KEY=VALUE", help=STORAGE_OPTION_HELP)


def locate(text: "str | os.PathLike", storage_options: list[str] | None = None, *, exists: bool = False):
    """A store or input ``Location`` from a command-line path or URL; ``--storage-option`` values are parsed
    (exit 2 on a bad one) and remembered for the bucket, so flows and workers started from here see them too.
    ``exists``: a local path must be an existing folder (a usage error otherwise, as for any missing argument
    path; an ``s3://`` store is checked when it is opened)."""
    from piv3etl.store.credentials import parse_storage_options
    from piv3etl.store.location import as_location, register_options

    try:
        options = parse_storage_options(storage_options)
        location = as_location(text, options or None)
    except Piv3Error as exc:
        _fail(str(exc), 2)
    if not location.is_local:
        register_options(location.url, options)
    elif exists and not location.path.is_dir():
        _fail(f"{text}: no such folder", 2)
    return location
