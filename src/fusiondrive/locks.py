"""One writer per output: an OS-level lock on every directory or file a command writes.

``hold(target, command)`` takes an exclusive ``flock`` on ``.<name>.lock`` beside ``target``
(beside, not inside, so a directory can be swapped in whole and emptiness checks stay
true). A second writer is refused at once with a one-line ``UserError`` naming the holder's
pid and command. The kernel drops a lock when its process dies however it dies, so a lock file
left by a killed run (a dead pid) is simply taken over. The lock file is removed on release;
parent directories created only to hold it are removed too when they stay empty.

collect, train, evaluate's output, report, dataset export (and the study runner) all use it.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import socket
from collections.abc import Iterator
from pathlib import Path

from fusiondrive.errors import UserError
from fusiondrive.fsio import describe

LOCK_SUFFIX = ".lock"


def lock_path(target: str | Path) -> Path:
    target = Path(os.path.abspath(target))
    return target.parent / f".{target.name}{LOCK_SUFFIX}"


def read_holder(path: Path) -> dict:
    try:
        data = json.loads(path.read_text() or "{}")
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def _missing_parents(directory: Path) -> list[Path]:
    missing = []
    while not directory.exists() and directory != directory.parent:
        missing.append(directory)
        directory = directory.parent
    return missing


@contextlib.contextmanager
def hold(target: str | Path, command: str) -> Iterator[Path]:
    """Hold the writer lock of ``target`` for the block; UserError if another process holds it."""
    path = lock_path(target)
    created = _missing_parents(path.parent)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise UserError(
            f"cannot create the directory of {target} ({describe(err, path.parent)}); choose another path"
        ) from err
    fd = -1
    try:
        while True:
            try:
                fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
            except OSError as err:
                raise UserError(
                    f"cannot create lock file {path} ({describe(err, path)}); choose a writable path"
                ) from err
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = read_holder(path)
                os.close(fd)
                fd = -1
                who = f"pid {holder.get('pid', '?')}"
                if holder.get("command"):
                    who = f"`fusiondrive {holder['command']}` ({who}"
                    who += f" on {holder['host']})" if holder.get("host") else ")"
                raise UserError(
                    f"{target} is being written by another {who}; wait for it to finish or choose "
                    "another output path"
                ) from None
            # The file may have been unlinked by its previous holder between open and flock.
            try:
                same = os.path.samestat(os.fstat(fd), os.stat(path))
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
            fd = -1
        os.ftruncate(fd, 0)
        record = {"pid": os.getpid(), "command": command, "host": socket.gethostname()}
        os.write(fd, json.dumps(record).encode())
        try:
            yield path
        finally:
            with contextlib.suppress(OSError):
                path.unlink()  # while still holding it, so no one locks a file about to vanish
    finally:
        if fd >= 0:
            os.close(fd)
        for directory in created:  # deepest first; only the ones this call made, only if empty
            with contextlib.suppress(OSError):
                directory.rmdir()
