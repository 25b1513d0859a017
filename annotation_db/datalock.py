"""The data folder's lock file: ``ufg serve`` holds it *shared* while it runs, ``ufg db restore`` *exclusively*, so
a restore never swaps the database and stores under a running server (which would go on writing into the files
moved aside) and a server does not start on a folder being restored.

``flock(2)`` on ``<data>/.serving.lock``: the kernel drops the lock when its process dies (a killed server leaves
no stale lock). A file system without ``flock`` (or a platform without ``fcntl``) gets no lock rather than an error.

Public: :func:`hold`, :class:`DataFolderBusyError`, :data:`LOCK_NAME`.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import IO

from server.errors import ConflictError

try:
    import fcntl
except ImportError:  # pragma: no cover - not POSIX
    fcntl = None  # type: ignore[assignment]

LOCK_NAME = ".serving.lock"


class DataFolderBusyError(ConflictError):
    code = "data_folder_busy"


def hold(data_dir: Path, exclusive: bool, what: str) -> IO[str]:
    """Lock ``data_dir`` (created if missing) shared or exclusively; the open lock file, which holds the lock
    until it is closed. :class:`DataFolderBusyError` (naming ``what`` was asked) when the other kind is held."""
    folder = Path(data_dir)
    folder.mkdir(parents=True, exist_ok=True)
    handle = open(folder / LOCK_NAME, "a+", encoding="utf-8")  # noqa: SIM115 (returned: the caller holds it)
    if fcntl is None:
        return handle
    try:
        fcntl.flock(handle.fileno(), (fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH) | fcntl.LOCK_NB)
    except BlockingIOError:
        handle.close()
        if exclusive:
            raise DataFolderBusyError(
                f"a studio server is running on the data folder {folder}: stop `ufg serve` first, then {what}"
            ) from None
        raise DataFolderBusyError(
            f"the data folder {folder} is being restored (`ufg db restore`): wait for it, then {what}"
        ) from None
    except OSError:  # no flock on this file system: go on unlocked
        return handle
    if exclusive:
        with contextlib.suppress(OSError):
            handle.seek(0)
            handle.truncate()
            handle.write(f"{os.getpid()}\n")
            handle.flush()
    return handle
