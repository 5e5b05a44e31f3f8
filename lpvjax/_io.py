"""Safe file I/O shared by every writer and reader of lpvjax.

- :func:`atomic_open` / :func:`atomic_write_text`: every file lpvjax writes
  (models, campaign folders, CSVs, figures) goes to a temporary file in the
  target's folder, is flushed and fsynced, and is then renamed over the
  target (``os.replace``, atomic on POSIX and Windows).  A write that fails
  or is interrupted half-way (full disk, file-size limit, Ctrl-C) leaves an
  existing target untouched and removes the temporary file.
- :func:`read_text`: UTF-8 (a byte-order mark is stripped), falling back to
  cp1252 and then Latin-1 for exports of Windows cyclers; an undecodable
  file is an error naming the file and the line.
- :func:`excerpt`: a short, printable quote of a line for an error message
  (never the raw bytes of an arbitrary file).
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import IO

from .errors import DataError

#: Longest excerpt of a file's line that an error message quotes (characters).
EXCERPT_CHARS = 60


def _umask() -> int:
    """The process umask, read without changing it (``os.umask`` is not thread-safe)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    return 0o022


def _fsync_dir(folder: Path) -> None:
    """Best effort: make the rename itself durable (not possible on every platform)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "w", *, encoding: str | None = "utf-8") -> Iterator[IO]:
    """Open a temporary file beside ``path`` for writing; on success rename it over ``path``.

    ``mode`` is ``"w"`` (text, ``encoding``) or ``"wb"`` (binary).  The
    temporary file is named ``.<name>.<random>.tmp<suffix>`` in the same
    folder (so the rename never crosses file systems, and tools that look at
    the suffix see the right one).  On any exception, ``KeyboardInterrupt``
    included, the temporary file is removed, the target is left as it was
    and the exception propagates.  The new file gets the permissions of the
    file it replaces, or the usual ``0o666 & ~umask`` for a new one.
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_open: mode {mode!r}; use 'w' or 'wb'.")
    path = Path(path)
    folder = path.parent
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=f".tmp{path.suffix}", dir=folder)
    try:
        try:
            perm = path.stat().st_mode & 0o7777
        except OSError:
            perm = 0o666 & ~_umask()
        os.chmod(tmp, perm)
        kwargs = {"encoding": encoding, "newline": ""} if mode == "w" else {}
        with os.fdopen(fd, mode, **kwargs) as fh:
            fd = -1  # owned by fh now
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException as e:
        if fd >= 0:
            os.close(fd)
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(e, OSError) and e.errno is not None:  # full disk, file-size limit ...: say what survived
            raise OSError(e.errno, f"{e.strerror or e}: {path} was not written; a file already there is "
                                   "unchanged") from e
        raise
    _fsync_dir(folder)


def atomic_write(path: str | os.PathLike, write_fn: Callable[[IO], object], mode: str = "w") -> Path:
    """Call ``write_fn(file)`` on a temporary file and rename it over ``path`` (see :func:`atomic_open`)."""
    with atomic_open(path, mode) as fh:
        write_fn(fh)
    return Path(path)


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` (UTF-8, ``\\n`` line ends kept) to ``path`` atomically; returns the path."""
    return atomic_write(path, lambda fh: fh.write(text))


# --------------------------------------------------------------------------
# reading


def excerpt(text: str, limit: int = EXCERPT_CHARS) -> str:
    """``text`` as a short quoted, printable excerpt: at most ``limit`` characters, escapes for
    non-printable characters (``repr`` style), and ``...`` where it was cut."""
    cut = len(text) > limit
    body = text[:limit]
    out = repr(body)
    return out[:-1] + "..." + out[-1] if cut else out


def clip(text: str, limit: int = EXCERPT_CHARS) -> str:
    """``text`` cut to ``limit`` characters (``...`` marks the cut), e.g. a ``repr`` for a message."""
    return text if len(text) <= limit else text[:limit] + "..."


#: Encodings tried in order for text files (BOM stripped by utf-8-sig); Latin-1 decodes any byte.
_FALLBACKS = ("cp1252", "latin-1")


def read_text(path: Path, what: str = "file") -> tuple[str, str]:
    """The text of ``path`` and the encoding that decoded it.

    UTF-8 first (a leading byte-order mark is stripped), then cp1252 (cycler
    exports on Windows, e.g. a ``°C`` header) and Latin-1.  A file that
    holds NUL bytes is not text: that is a :class:`DataError` naming the
    file and the line, without quoting it.
    """
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise DataError(f"{path}: {what} not found.") from None
    except IsADirectoryError:
        raise DataError(f"{path}: is a folder, not a {what}.") from None
    except PermissionError:
        raise DataError(f"{path}: {what} cannot be read (permission denied).") from None
    nul = raw.find(b"\x00")
    if nul >= 0:
        line = raw.count(b"\n", 0, nul) + 1
        raise DataError(
            f"{path}, line {line}: holds a NUL byte, so it is not a text {what} (a binary file, or "
            "UTF-16 text: save it as UTF-8 CSV)."
        )
    try:
        return raw.decode("utf-8-sig"), "utf-8"
    except UnicodeDecodeError as e:
        first_error = e
    if raw.startswith(b"\xef\xbb\xbf"):  # a UTF-8 byte-order mark on text that is not UTF-8 after all
        raw = raw[3:]
    for enc in _FALLBACKS:
        try:
            return raw.decode(enc), enc
        except UnicodeDecodeError:
            continue
    line = raw.count(b"\n", 0, first_error.start) + 1  # pragma: no cover - Latin-1 decodes any byte
    raise DataError(f"{path}, line {line}: cannot be decoded as UTF-8, cp1252 or Latin-1; save it as UTF-8.")
