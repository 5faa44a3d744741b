"""One exception hierarchy for the whole library.

Every class also subclasses the matching builtin (as zarr-python does), so callers may catch either
``piv3etl.errors.InputError`` or plain ``ValueError``. Messages say what, where, why and, when there is one, the fix.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import ParamSpec, TypeVar

P = ParamSpec("P")
R = TypeVar("R")


class Piv3Error(Exception):
    """Root of all piv3etl errors."""


class InputError(Piv3Error, ValueError):
    """An input file cannot be used as it is."""


class EmptyInputError(InputError):
    """The file has zero bytes."""


class CorruptInputError(InputError):
    """The file claims a format but its content is damaged, truncated or inconsistent."""


class UnsupportedFormatError(InputError):
    """The content is a format we do not ingest (or not the one its name claims)."""


class SvoV1Unsupported(UnsupportedFormatError):
    """An SVO v1 file and no vendor SDK (only Stereolabs' ``pyzed`` reads that format)."""


class ExtensionMismatchError(UnsupportedFormatError):
    """The file extension names one format, the magic bytes another."""


class NoRawDataError(CorruptInputError):
    """A raw container (e.g. a cut-down CR2) holds headers and thumbnails but no raw image data."""


class CalibrationError(InputError):
    """A calibration file is missing a key or does not fit the images."""


class ConfigError(Piv3Error, ValueError):
    """A configuration value is invalid."""


class StoreError(Piv3Error, OSError):
    """The output store is missing, locked, of another layout version, or inconsistent."""


class StoreLayoutError(StoreError):
    """The store was written by an incompatible layout or schema version."""


class ArrayReadError(StoreError):
    """A stored chunk cannot be fetched or decoded (names the array, the chunk and its codec)."""


class WindowError(Piv3Error, IndexError):
    """A read asked for pixels outside an array (names the array and its shape)."""


class SchemaError(Piv3Error, ValueError):
    """A manifest table does not match its JSON schema."""


class AlignmentError(Piv3Error, ValueError):
    """Recordings could not be aligned in time."""


class TrackingError(Piv3Error, ValueError):
    """Two frames of a ZED recording could not be related (too few matches with depth)."""


def describe(exc: BaseException) -> tuple[str, str]:
    """Return ``(error_type, message)`` for a failures row: our class name, or the builtin's, and its message."""
    message = str(exc) or repr(exc)
    return type(exc).__name__, message


class ModelNotFoundError(Piv3Error, FileNotFoundError):
    """No model file where the configuration (or the optional extra) says one should be."""


class MigrationRequiredError(StoreLayoutError):
    """The store's manifests are in an older layout; ``piv3etl migrate STORE`` converts them in place."""


class TableCommitError(StoreError):
    """A manifest table could not be committed (a conflicting writer that retries did not resolve, a bad table)."""


class StorageAccessError(StoreError):
    """Object storage cannot be used: the endpoint is unreachable, the credentials are refused, the bucket is
    missing or not writable. The message names the URL (never a secret) and the cause."""


class StoreLockedError(StoreError):
    """Another live run holds the store's lease (or lock)."""


class LeaseLostError(StoreError):
    """This run's lease on the store expired and another run took it over; nothing more is committed."""


class InputReadError(InputError):
    """An input object vanished or changed while it was read (object storage)."""


class UnreadableEntryError(InputError):
    """An entry of the capture tree that discovery cannot or will not read: a symlink loop, a dangling link, a link
    leaving the capture, a directory or file without read permission, a FIFO or device, a name that is not valid
    UTF-8. Recorded and skipped; the rest of the tree goes on."""


class ParserError(CorruptInputError):
    """One of our own parsers (content sniffing, TIFF/EXIF, ``.conf``, ``calib.txt``, ``time.txt``, SVO2/MCAP,
    ffmpeg's output, LibRaw's metadata) met bytes it could not make sense of; the message names the file, the
    parser and where. Raised in place of the parser's internal exception (``IndexError``, ``struct.error``, …)."""


class ViewerError(Piv3Error, RuntimeError):
    """``piv3etl view`` could not start the Rerun web viewer."""


class ViewerNotInstalledError(ViewerError, ImportError):
    """``piv3etl view`` needs the optional ``view`` extra (the Rerun SDK), which is not installed."""


class ViewSelectionError(Piv3Error, LookupError):
    """``piv3etl view`` was asked for a video set or photo scene the store does not hold."""


class NothingToViewError(ViewSelectionError):
    """What ``piv3etl view`` was asked for exists, but none of it can be shown (e.g. a set with no aligned frame)."""


class NoPatchPairsError(Piv3Error, LookupError):
    """A patch-pair selection (``PatchPairs``, ``piv3etl pairs``) holds no pair; the message says why and what
    to change (register the pair first, a smaller patch, ``min_status="weak"``)."""


class ExportSelectionError(Piv3Error, LookupError):
    """``piv3etl export`` was asked for a set the store does not hold, or one that lacks what the layout needs
    (a ZED recording, poses, every camera aligned); the message names the set, what is missing and what exists."""


class ExportTargetError(Piv3Error, FileExistsError):
    """The export's output folder holds something that is not an export of ours (or one of another layout):
    refused unless ``--overwrite``."""


def parser_boundary(where: str, parser: str, exc: BaseException) -> Piv3Error:
    """The error to raise when ``parser`` failed on ``where`` with an internal exception: ours pass unchanged."""
    if isinstance(exc, Piv3Error):
        return exc
    detail = str(exc) or type(exc).__name__
    return ParserError(
        f"{where}: the {parser} failed on this file ({type(exc).__name__}: {detail}); the file "
        "is damaged or not what its name says"
    )


def guarded_parser(parser: str) -> Callable[[Callable[P, R]], Callable[P, R]]:
    """Decorator for a parser's public entry point whose first argument names the input (a path, or the text with
    ``where=``): any internal exception becomes a ``ParserError`` naming the input and the parser. ``OSError``
    (the file itself cannot be read) and ``MemoryError`` pass through: they are not about the bytes."""
    import functools

    def wrap(fn: Callable[P, R]) -> Callable[P, R]:
        @functools.wraps(fn)
        def guarded(*args: P.args, **kwargs: P.kwargs) -> R:
            try:
                return fn(*args, **kwargs)
            except (Piv3Error, OSError, MemoryError):
                raise
            except Exception as exc:  # noqa: BLE001 - the boundary itself
                source = args[0] if args else "input"
                where = kwargs.get("where") or (source if not isinstance(source, str) or len(source) < 300 else "input")
                raise parser_boundary(str(where), parser, exc) from exc

        return guarded

    return wrap
