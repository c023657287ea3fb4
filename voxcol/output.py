"""The files a run writes besides the USD: its metrics CSV, streamed to a temporary
file and renamed into place, and the locks that keep two runs off one output."""

from __future__ import annotations

import csv
import fcntl
import os
from pathlib import Path

from .usd_writer import OutputError

__all__ = ["MetricsFile", "OutputLock"]


class MetricsFile:
    """The metrics CSV, a row a frame, streamed to ``.<name>.tmp-<pid>`` beside ``path``
    (the columns are the first row's keys): ``finish()`` completes it on disk,
    ``commit()`` renames it onto ``path``, ``abort()`` removes it. A write that fails
    raises OutputError after removing the temporary file."""

    def __init__(self, path: Path):
        self.path = path
        self.temp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
        self._writer = None
        try:
            self._file = open(self.temp, "w", newline="")
        except OSError as e:
            self._fail(e)

    def write(self, row: dict) -> None:
        try:
            if self._writer is None:
                self._writer = csv.DictWriter(self._file, fieldnames=list(row))
                self._writer.writeheader()
            self._writer.writerow(row)
        except OSError as e:
            self._fail(e)

    def finish(self) -> None:
        try:
            self._file.flush()
            os.fsync(self._file.fileno())  # complete on disk before the rename
            self._file.close()
        except OSError as e:
            self._fail(e)

    def commit(self) -> None:
        try:
            os.replace(self.temp, self.path)
        except OSError as e:
            self._fail(e)

    def abort(self) -> None:
        try:
            if hasattr(self, "_file"):
                self._file.close()
        except OSError:  # flushing what is buffered fails again on a full disk; closed anyway
            pass
        try:
            os.remove(self.temp)
        except FileNotFoundError:
            pass

    def _fail(self, e: OSError):
        self.abort()
        raise OutputError(f"cannot write metrics {os.path.abspath(self.path)!r}: {e.strerror or e}") from None


class OutputLock:
    """Exclusive ``flock``s on ``<path>.lock`` beside each output path, held for a run,
    so that two runs never write the same files (their temporary files differ, but the
    last to finish would replace the other's USD or pair it with its own CSV). A path
    another process holds raises OutputError at once, naming that process: waiting
    would only let the second run overwrite the first's results later. The lock files
    are removed on release; a lock left by a killed run is released by the kernel,
    and its file is reused."""

    def __init__(self, paths: dict[Path, str]):
        self._held: list[tuple[str, int]] = []
        try:
            # In the given order, so a busy run is reported by its USD path; taking
            # them without waiting, no order can deadlock.
            for path, what in {os.path.abspath(p): what for p, what in paths.items()}.items():
                self._held.append(self._take(path, what))
        except BaseException:
            self.release()
            raise

    @staticmethod
    def _take(path: str, what: str) -> tuple[str, int]:
        lock = path + ".lock"
        while True:
            try:
                fd = os.open(lock, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
            except OSError as e:
                raise OutputError(f"cannot write {what} {path!r}: cannot create its lock {lock!r}: "
                                  f"{e.strerror or e}") from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = os.read(fd, 32).decode(errors="replace").strip() or "?"
                os.close(fd)
                raise OutputError(f"cannot write {what} {path!r}: another voxcol run (pid {holder}) is writing it "
                                  f"(it holds {lock!r}); wait for it to end or choose another path") from None
            # The previous holder removes the file on release: if it did so after our
            # open, our lock is on a name no one else sees, so start again.
            try:
                current = os.path.samestat(os.fstat(fd), os.stat(lock))
            except FileNotFoundError:
                current = False
            if current:
                os.ftruncate(fd, 0)
                os.write(fd, f"{os.getpid()}\n".encode())
                return lock, fd
            os.close(fd)

    def release(self) -> None:
        while self._held:
            lock, fd = self._held.pop()
            try:
                os.remove(lock)  # while still locked, so no other run is holding this file
            except FileNotFoundError:
                pass
            os.close(fd)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.release()
