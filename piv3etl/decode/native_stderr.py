"""Catch what native decoders (LibRaw, libjpeg, libpng) print on file descriptor 2.

They report corrupt data as warnings and carry on, returning damaged pixels; the only trace is a line on stderr
("Corrupt JPEG data: …", "<file>: data corrupted at N"). ``watch_stderr`` redirects fd 2 to a temporary file for
the duration of a native call and raises ``CorruptInputError`` when a line matches one of the given patterns;
anything else that was printed meanwhile is passed through to the real stderr.
"""

from __future__ import annotations

import contextlib
import os
import re
import tempfile
import threading
from collections.abc import Iterator

from piv3etl.errors import CorruptInputError

JPEG_CORRUPT = re.compile(r"Corrupt JPEG data|Premature end of JPEG file|Invalid JPEG file structure")
PNG_CORRUPT = re.compile(r"libpng error")
# LibRaw decodes JPEG-compressed raw data (lossy DNG, thumbnails) with libjpeg, so its warnings count too.
LIBRAW_CORRUPT = re.compile(r"data corrupted at|unexpected end of file|" + JPEG_CORRUPT.pattern, re.IGNORECASE)

_lock = threading.Lock()  # fd 2 is process-wide: one redirection at a time


@contextlib.contextmanager
def watch_stderr(where: str, pattern: re.Pattern[str]) -> Iterator[None]:
    with _lock, tempfile.TemporaryFile(mode="w+b") as sink:
        saved = os.dup(2)
        os.dup2(sink.fileno(), 2)
        try:
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            sink.seek(0)
            text = sink.read().decode("utf-8", "replace")
            bad = [line.strip() for line in text.splitlines() if pattern.search(line)]
            others = "".join(line + "\n" for line in text.splitlines() if not pattern.search(line))
            if others:
                os.write(2, others.encode())
        if bad:
            raise CorruptInputError(f"{where}: the decoder reports corrupt data ({'; '.join(bad[:3])})")
