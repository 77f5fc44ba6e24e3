"""Atomic file writes: write to a temporary file in the target's directory, then ``os.replace``.

A reader never sees a half-written file, and an interrupted write leaves the previous version
(or nothing) in place, never a truncated one.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import secrets
import signal
import threading
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any, BinaryIO


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike[str]) -> Iterator[BinaryIO]:
    """Context manager yielding a binary file; on a clean exit it becomes ``path`` atomically.

    The temporary file lives next to ``path`` (same file system, so ``os.replace`` is atomic),
    is created with mode 0o666 minus the umask (like a plain ``open``), is fsynced before the
    rename and is removed if the block raises.  A Ctrl-C (SIGINT) that arrives during the write is
    held back until the file is in place (:func:`sigint_deferred`), so an interrupted run keeps the
    checkpoint it was writing and reports a plain ``KeyboardInterrupt``.
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    with sigint_deferred():
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        try:
            with os.fdopen(fd, "wb") as f:
                yield f
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except BaseException:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
            raise


@contextlib.contextmanager
def sigint_deferred() -> Iterator[None]:
    """Hold back Python's ``KeyboardInterrupt`` for the block and raise it when the block ends.

    A SIGINT inside a library write (``np.savez``'s zip stream) would otherwise surface as that
    library's own error (``ValueError: Can't close the ZIP file ...``) and lose the file.  Only
    Python's default handler in the main thread is replaced; elsewhere, and where a program installed
    its own handler or ignores SIGINT, the block runs as it is.
    """
    if (threading.current_thread() is not threading.main_thread()
            or signal.getsignal(signal.SIGINT) is not signal.default_int_handler):
        yield
        return
    caught: list[int] = []
    signal.signal(signal.SIGINT, lambda signum, frame: caught.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    if caught:
        raise KeyboardInterrupt


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically; returns the path."""
    with atomic_open(path) as f:
        f.write(data)
    return Path(path)


def atomic_write_text(path: str | os.PathLike[str], text: str, encoding: str = "utf-8") -> Path:
    """Write ``text`` to ``path`` atomically; returns the path."""
    return atomic_write_bytes(path, text.encode(encoding))


def atomic_savez(path: str | os.PathLike[str], arrays: Mapping[str, Any]) -> Path:
    """``np.savez`` of ``arrays`` to ``path`` atomically; returns the path."""
    import numpy as np

    with atomic_open(path) as f:
        np.savez(f, **arrays)
    return Path(path)


def jsonable(x: Any) -> Any:
    """A copy of ``x`` that strict JSON can hold: NumPy / JAX arrays and scalars become Python
    numbers and lists, paths strings, tuples lists, mapping keys strings, and non-finite floats
    ``None`` (JSON has no NaN or infinity)."""
    if isinstance(x, Mapping):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, Path):
        return str(x)
    if isinstance(x, (str, bool, int)) or x is None:
        return x
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if hasattr(x, "__array__"):  # NumPy / JAX arrays and scalars
        import numpy as np

        a = np.asarray(x)
        return jsonable(a.tolist() if a.ndim else a.item())
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def dumps(doc: Any, indent: int | None = None) -> str:
    """Strict JSON text of :func:`jsonable` ``(doc)``."""
    return json.dumps(jsonable(doc), indent=indent, allow_nan=False)


class DirectoryInUse(ValueError):
    """Another process holds the output directory's lock (see :func:`lock_dir`)."""


LOCK_FILE = ".lock"


@contextlib.contextmanager
def lock_dir(path: str | os.PathLike[str], what: str = "--out") -> Iterator[Path]:
    """Hold an exclusive lock on the directory ``path`` (created if missing) for the block.

    One writer per output folder: a second process that asks for the lock while the first
    holds it gets :class:`DirectoryInUse` at once (no waiting), with the holder's pid in the
    message.  The lock is an advisory ``flock`` on ``path/.lock``; the operating system drops it
    when the holder exits, even by ``kill -9``, so a stale lock file never blocks a later run.
    Where ``fcntl`` is missing (Windows) the block runs unlocked.  A folder this call created is
    removed again when the block raises while the folder holds nothing but the lock file (a run
    refused before it wrote anything leaves nothing behind).
    """
    path = Path(path)
    created = not path.exists()
    path.mkdir(parents=True, exist_ok=True)
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        yield path
        return
    fd = os.open(path / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o666)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "unknown"
            raise DirectoryInUse(f"{what} {path} is in use by another run (pid {holder}); wait for it to finish "
                                 f"or choose another {what}") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        try:
            yield path
        except BaseException:
            if created and os.listdir(path) == [LOCK_FILE]:
                with contextlib.suppress(OSError):  # removed while still locked; a newcomer fails loudly
                    os.unlink(path / LOCK_FILE)
                    os.rmdir(path)
            raise
    finally:
        os.close(fd)  # releases the lock
