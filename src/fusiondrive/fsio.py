"""Writing files safely: the one owner of atomic writes and of write-failure messages.

Every file fusiondrive writes goes through ``atomic_path`` (or its wrappers
``write_bytes_atomic`` / ``write_json_atomic``): the data goes to a temporary file in the same
directory, is flushed to disk, and is moved over the target with ``os.replace``, so a reader
sees the old file or the complete new one, never a torn one. ``write_errors(path)`` turns an
``OSError`` from the file system (disk full, read-only, no permission) into a one-line
``WriteFailure`` that names the device and the path; ``check_writable`` probes a directory
before long work starts.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from fusiondrive.errors import UserError

TMP_SUFFIX = ".tmp"  # temp files are ``.<name>.<random>.tmp``; a killed writer's leftovers match ``.*.tmp``


class WriteFailure(UserError):
    """The file system refused a write (full, read-only, no permission): one line, exit 1."""

    exit_code = 1


def device_of(path: Path) -> str:
    """The mount point holding ``path`` (for messages such as "no space left on /data")."""
    probe = Path(os.path.abspath(path))
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    while not os.path.ismount(probe) and probe != probe.parent:
        probe = probe.parent
    return str(probe)


_REASONS = {
    errno.ENOSPC: "no space left on {device}",
    errno.EDQUOT: "disk quota exceeded on {device}",
    errno.EROFS: "{device} is mounted read-only",
    errno.EACCES: "permission denied",
    errno.EPERM: "operation not permitted",
    errno.ENOTDIR: "a parent of the path is a file, not a directory",
    errno.ENOENT: "its directory does not exist",
}


def _errno_of(err: BaseException) -> int | None:
    """The errno of an OSError; h5py's wrapped HDF5 errors carry it only in the message text."""
    code = getattr(err, "errno", None)
    if isinstance(code, int):
        return code
    text = str(err)
    if "No space left" in text or "errno = 28" in text:
        return errno.ENOSPC
    if "Disk quota exceeded" in text:
        return errno.EDQUOT
    if "Read-only file system" in text:
        return errno.EROFS
    if "Permission denied" in text:
        return errno.EACCES
    return None


def is_write_error(err: BaseException) -> bool:
    return isinstance(err, OSError) and _errno_of(err) in _REASONS


def describe(err: BaseException, path: str | Path) -> str:
    """A short reason for a write error: "no space left on /data", "permission denied", ..."""
    template = _REASONS.get(_errno_of(err) or -1)
    return template.format(device=device_of(Path(path))) if template else f"{type(err).__name__}: {err}"


def write_failure(err: BaseException, path: str | Path) -> WriteFailure:
    """A one-line ``WriteFailure`` for ``err`` raised while writing ``path``."""
    return WriteFailure(f"{describe(err, path)} writing {path}; nothing half-written was kept")


_quiet_hook_installed = False


def _quiet_after_write_failure() -> None:
    """Drop the echoes of a failed write that HDF5 objects print from their destructors
    ("Exception ignored in ... (file write failed ... errno = 28 ...)"): the write error itself
    is reported once, as a ``WriteFailure``. Other unraisable exceptions are untouched."""
    global _quiet_hook_installed
    if _quiet_hook_installed:
        return
    previous = sys.unraisablehook

    def hook(unraisable: Any) -> None:
        value = unraisable.exc_value
        if isinstance(value, (RuntimeError, OSError)) and _errno_of(value) in _REASONS:
            return
        previous(unraisable)

    sys.unraisablehook = hook
    _quiet_hook_installed = True


@contextlib.contextmanager
def write_errors(path: str | Path) -> Iterator[None]:
    """Turn file-system write errors raised inside the block into one-line ``WriteFailure``."""
    _quiet_after_write_failure()  # HDF5 echoes a failed write from destructors, before it raises
    previous_excepthook = sys.excepthook  # Cython destructors print through it first

    def excepthook(kind: Any, value: Any, tb: Any) -> None:
        if not (isinstance(value, (RuntimeError, OSError)) and _errno_of(value) in _REASONS):
            previous_excepthook(kind, value, tb)

    sys.excepthook = excepthook
    try:
        yield
    except WriteFailure:
        raise
    except (OSError, RuntimeError) as err:  # h5py reports some failed writes as RuntimeError
        if _errno_of(err) not in _REASONS or (isinstance(err, RuntimeError) and "errno" not in str(err)):
            raise
        raise write_failure(err, path) from err
    finally:
        sys.excepthook = previous_excepthook


def fsync_dir(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:  # not every platform can open a directory
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temp path next to ``path``; on success fsync it and ``os.replace`` it into place.

    On any failure (or interruption) the temp file is removed and ``path`` is untouched;
    file-system write errors come out as ``WriteFailure``.
    """
    path = Path(path)
    with write_errors(path):
        fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=TMP_SUFFIX, dir=path.parent)
        os.close(fd)
    tmp = Path(tmp_name)
    try:
        os.chmod(tmp, 0o666 & ~_current_umask())  # mkstemp makes 0600; the result should look like a new file
        with write_errors(path):
            yield tmp
            with open(tmp, "rb+") as handle:
                os.fsync(handle.fileno())
            os.replace(tmp, path)
        fsync_dir(path.parent)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_bytes_atomic(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (creating its directory)."""
    path = Path(path)
    with write_errors(path):
        path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_json_atomic(path: str | Path, data: Any) -> None:
    write_bytes_atomic(path, (json.dumps(data, indent=2, sort_keys=True) + "\n").encode())


def check_writable(directory: str | Path, what: str = "--out") -> None:
    """Probe that files can be created in ``directory`` (created if missing); UserError if not."""
    directory = Path(directory)
    try:
        directory.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".fusiondrive-write-test.", suffix=TMP_SUFFIX, dir=directory)
        os.close(fd)
        os.unlink(probe)
    except OSError as err:
        raise UserError(
            f"{what} {directory} is not writable ({describe(err, directory)}); choose another path"
        ) from err


def remove_stale_temp_files(directory: str | Path) -> list[Path]:
    """Delete temp files a killed writer left behind; they are never valid data."""
    stale = sorted(Path(directory).glob(f".*{TMP_SUFFIX}"))
    for path in stale:
        path.unlink(missing_ok=True)
    return stale
