"""What every ``piv3etl`` command shares: the two consoles, exit codes and how errors become one line."""

from __future__ import annotations

import contextlib
import contextvars
import functools
import inspect
import os
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn

import typer
from rich.console import Console
from rich.markup import escape
from typer.core import TyperArgument, TyperCommand, TyperGroup, TyperOption

from piv3etl.errors import Piv3Error

if TYPE_CHECKING:  # the CLI starts without importing the store layer
    from piv3etl.store.location import Location


class _Console(Console):
    """A rich console that wraps only on a terminal: into a file or a pipe a message stays one line (a log
    reader or ``grep`` gets whole sentences, a pid is not cut from its sentence)."""

    def print(self, *objects: Any, **options: Any) -> None:
        if not self.is_terminal:
            options.setdefault("soft_wrap", True)
        super().print(*objects, **options)


console = _Console(stderr=True)  # messages, progress, errors
out = _Console()  # results: rows, JSON, paths written

EXIT_FAILED_INPUTS = 3
EXIT_LOCKED = 4


def _fail(message: str, code: int = 1) -> NoReturn:
    console.print(f"[bold red]error:[/] {escape(message)}")  # a message's [brackets] are text, not markup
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


# ``--verbose`` of the running command, for the commands that have no use for it beyond tracebacks.
_verbose = contextvars.ContextVar("piv3etl_verbose", default=False)


@contextlib.contextmanager
def _reported(what: str, verbose: bool = False) -> Iterator[None]:
    """Known failures become one line and their exit code; anything else too, without a traceback unless
    ``--verbose``."""
    from piv3etl.store.lock import StoreLockedError

    verbose = verbose or _verbose.get()
    try:
        yield
    except (typer.Exit, typer.Abort, typer.TyperException):  # usage errors keep their own message and code
        raise
    except StoreLockedError as exc:
        _fail(str(exc), EXIT_LOCKED)
    except Piv3Error as exc:
        _fail(str(exc))
    except Exception as exc:
        if verbose:
            raise
        _fail(f"{what} stopped by an internal error: {type(exc).__name__}: {exc} (rerun with --verbose)")


STORAGE_OPTION_HELP = (
    "S3 setting KEY=VALUE (endpoint_url, region, profile, access_key_id, secret_access_key, "
    "session_token, allow_http, array_client); repeatable. Default: the AWS environment/profile."
)


def storage_options_param() -> Any:
    return typer.Option([], "--storage-option", metavar="KEY=VALUE", help=STORAGE_OPTION_HELP)


def locate(text: str | os.PathLike[str], storage_options: list[str] | None = None, *, exists: bool = False) -> Location:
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


def locate_store(text: str | os.PathLike[str], storage_options: list[str] | None = None) -> Location:
    """The ``Location`` of a store a command reads: a local path that does not exist, or a capture folder given
    in its place, is a usage error (exit 2) that says which of the two it is and what to give instead."""
    location = locate(text, storage_options)
    if location.is_local:
        from piv3etl.store.manifest import not_a_store_reason

        reason = not_a_store_reason(location)
        # A folder with manifests but no arrays is a store of an older layout or a damaged one: the command's
        # own checks name what to do (migrate, verify), so it is not turned away here.
        if reason is not None and not (location.path / "manifests").is_dir():
            _fail(reason, 2)
    return location


def refuse_if_in_use(root: Location, wait_s: float) -> None:
    """Exit 4 at once (after ``--wait``) when another run holds the store: before a cluster starts."""
    from piv3etl.store.lock import StoreLease

    StoreLease(root, "preflight", wait_s=wait_s).wait_until_free()


# ---- one spelling per concept: every command is declared through `command` --------------------------------------


def _without_flag_types(params: list[Any]) -> list[Any]:
    """A flag takes no value, so its help shows no type (typer would show ``<bool>``)."""
    for p in params:
        if getattr(p, "is_flag", False) and p.metavar is None:
            p.metavar = ""
    return params


class MultiValueCommand(TyperCommand):
    """A repeatable option also takes several values at once: ``--runs A B`` means ``--runs A --runs B``.

    Values are spread only once every positional argument of the command has been given before the option, so
    an old call such as ``register --pair zed:canon STORE`` keeps meaning what it meant."""

    def parse_args(self, ctx: Any, args: list[str]) -> list[str]:
        return super().parse_args(ctx, spread_values(self, list(args)))

    def get_params(self, ctx: Any) -> list[Any]:
        return _without_flag_types(super().get_params(ctx))


class CommandsGroup(TyperGroup):
    """The app and its sub-apps (``nvs``): flags without a type in their help too."""

    def get_params(self, ctx: Any) -> list[Any]:
        return _without_flag_types(super().get_params(ctx))


def spread_values(command: TyperCommand, args: list[str]) -> list[str]:
    """``args`` with each extra value after a repeatable option preceded by that option again."""
    valued = {
        name: p
        for p in command.params
        if isinstance(p, TyperOption) and not p.is_flag and not p.count
        for name in p.opts
    }
    # Positionals the call must give before values are spread: the required ones, and INPUT where it is optional
    # only so that the old ``INPUT --store STORE`` spelling still parses.
    legacy = any(p.name == "legacy_store" for p in command.params)
    positionals = sum(
        1
        for p in command.params
        if isinstance(p, TyperArgument) and (p.required or (legacy and p.name == "input_root"))
    )
    if any(isinstance(p, TyperArgument) and p.nargs == -1 for p in command.params):
        return args  # a variadic argument would be ambiguous with spread values
    spread: list[str] = []
    seen_positionals, repeating = 0, None
    i = 0
    while i < len(args):
        token = args[i]
        if token == "--":
            spread += args[i:]
            break
        if token.startswith("-") and token != "-":
            name, _, inline = token.partition("=")
            option = valued.get(name)
            repeating = name if option is not None and option.multiple else None
            takes_next = option is not None and not inline and i + 1 < len(args)
            spread += args[i : i + 2] if takes_next else [token]
            i += 2 if takes_next else 1
            continue
        if repeating and seen_positionals >= positionals:
            spread += [repeating, token]
        else:
            repeating = None
            seen_positionals += 1
            spread.append(token)
        i += 1
    return spread


def command(
    app: typer.Typer, name: str | None = None, *, examples: tuple[str, ...]
) -> Callable[[Callable[..., Any]], Any]:
    """``app.command`` with repeatable options that take several values and an ``Examples:`` epilog (every
    command's help ends with one or two). The docstring's paragraphs become the help, re-flowed by the
    terminal's width instead of the source's line breaks."""
    epilog = "Examples:\n\n" + "\n\n".join(f"  $ {line}" for line in examples)

    def declare(function: Callable[..., Any]) -> Any:
        help_text = reflowed(function.__doc__ or "")
        return app.command(name, cls=MultiValueCommand, epilog=epilog, help=help_text)(_with_verbose(function))

    return declare


def _with_verbose(function: Callable[..., Any]) -> Callable[..., Any]:
    """``function`` with a ``--verbose/-v`` option if it has none (the top-level help promises it everywhere),
    run inside ``_reported``: an unexpected error of any command is one line unless ``--verbose``."""
    signature = inspect.signature(function)
    own = "verbose" in signature.parameters
    what = function.__name__.removesuffix("_command")

    @functools.wraps(function)
    def run(*args: Any, **kwargs: Any) -> Any:
        verbose = kwargs["verbose"] if own else kwargs.pop("verbose")
        token = _verbose.set(bool(verbose))
        try:
            with _reported(what, verbose):
                return function(*args, **kwargs)
        finally:
            _verbose.reset(token)

    if not own:
        extra = inspect.Parameter("verbose", inspect.Parameter.KEYWORD_ONLY, default=verbose_option(), annotation=bool)
        run.__signature__ = signature.replace(parameters=[*signature.parameters.values(), extra])  # type: ignore[attr-defined]
        run.__annotations__ = {**function.__annotations__, "verbose": "bool"}
    return run


class CommandGroup:
    """The commands one module declares; ``piv3etl.cli`` adds every group to the app, so no command module
    imports the app (and the package's layout is its list of command groups)."""

    def __init__(self) -> None:
        self._declared: list[tuple[Callable[..., Any], str | None, tuple[str, ...]]] = []

    def command(self, name: str | None = None, *, examples: tuple[str, ...]) -> Callable[[Callable[..., Any]], Any]:
        def declare(function: Callable[..., Any]) -> Any:
            self._declared.append((function, name, examples))
            return function

        return declare

    def register(self, app: typer.Typer) -> None:
        for function, name, examples in self._declared:
            command(app, name, examples=examples)(function)


def reflowed(text: str) -> str:
    """Paragraphs of ``text`` (separated by blank lines), each joined into one line."""
    paragraphs = inspect.cleandoc(text).split("\n\n")
    return "\n\n".join(" ".join(line.strip() for line in p.splitlines()) for p in paragraphs)


def store_argument(what: str = "Store (a path or s3://bucket/prefix).", *, required: bool = True) -> Any:
    return typer.Argument(... if required else None, metavar="STORE", show_default=False, help=what)


def legacy_store_option() -> Any:
    """``--store`` where it existed before the store became the first argument everywhere: hidden, still read."""
    return typer.Option(None, "--store", hidden=True, help="Old spelling of STORE (kept for scripts).")


FORMATS = ("table", "csv", "json", "jsonl")


def choice_option(default: str, flag: str, choices: tuple[str, ...], help: str) -> Any:
    """An option with a fixed set of values: the help lists them (``a|b``) and any other value is a usage error
    (exit 2) that names them."""

    def check(value: str) -> str:
        if value not in choices:
            listed = " or ".join(choices) if len(choices) < 3 else f"{', '.join(choices[:-1])} or {choices[-1]}"
            raise typer.BadParameter(f"{value!r}: use {listed}")
        return value

    return typer.Option(default, flag, metavar="|".join(choices), callback=check, help=help)


def format_option(default: str = "table", formats: tuple[str, ...] = FORMATS) -> Any:
    return choice_option(
        default,
        "--format",
        formats,
        "Output: table (piped: aligned columns, never wrapped), csv, json (one document) or jsonl (one object "
        "per line); ISO 8601 times, full precision.",
    )


def store_then_input(first: str, second: str | None, legacy_store: str | None, name: str) -> tuple[str, str]:
    """``(store, input)`` from ``COMMAND STORE INPUT`` or the old ``COMMAND INPUT --store STORE``.

    Swapping the two would write a store into the capture folder, so a local pair that looks swapped (the
    "input" holds manifest tables, or the "store" holds IMAGE_DATA / VIDEO_DATA) is refused."""
    if legacy_store is not None:
        if second is not None:
            _fail(f"give the store once: piv3etl {name} STORE INPUT (or the old INPUT --store STORE)", 2)
        store, input_root = legacy_store, first
    elif second is None:
        _fail(f"missing INPUT: piv3etl {name} STORE INPUT (the store comes first)", 2)
    else:
        store, input_root = first, second
    if "://" not in store and "://" not in input_root:
        from piv3etl.store.manifest import CAPTURE_FOLDERS

        store_path, input_path = Path(store), Path(input_root)
        if (input_path / "manifests").is_dir() or any((store_path / d).is_dir() for d in CAPTURE_FOLDERS):
            _fail(
                f"{input_root!r} looks like a store and {store!r} like a capture: the store comes first "
                f"(piv3etl {name} STORE INPUT)",
                2,
            )
    return store, input_root


def print_dashboard(url: str) -> None:
    console.print(f"Dask dashboard: {url}")


# Options shared by the commands that run a job on Dask (ingest, stats, register): one spelling, one help text.
def workers_option() -> Any:
    return typer.Option(2, "--workers", min=1, max=256, help="Local Dask worker processes.")


def dask_address_option() -> Any:
    return typer.Option(None, "--dask-address", help="Join this Dask scheduler instead.")


def serial_option() -> Any:
    return typer.Option(False, "--serial", help="Run in this process (no Prefect, no Dask).")


def wait_option() -> Any:
    return typer.Option(0.0, "--wait", min=0, help="Wait up to this many seconds for a locked store.")


def verbose_option() -> Any:
    return typer.Option(False, "--verbose", "-v", help="Show Prefect/Dask logs and tracebacks.")
