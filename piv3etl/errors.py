"""One exception hierarchy for the whole library.

Every class also subclasses the matching builtin (as zarr-python does), so callers may catch either
``piv3etl.errors.InputError`` or plain ``ValueError``. Messages say what, where, why and, when there is one, the fix.
"""

from __future__ import annotations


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


class SchemaError(Piv3Error, ValueError):
    """A manifest table does not match its JSON schema."""


class AlignmentError(Piv3Error, ValueError):
    """Recordings could not be aligned in time."""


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
