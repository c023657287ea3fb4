"""The file side of USD output: a stage written to a temporary file and moved into place.

``UsdFile`` is the base of ``voxcol.usd_writer.UsdWriter``: it owns the temporary
file's lifecycle (create, periodic save, close with fsync and ``os.replace``, abort,
context manager, garbage collection) and leaves what goes on the stage to the
subclass. ``OutputError`` is what every voxcol output raises when a file cannot be
written.
"""

from __future__ import annotations

import os
import re
import warnings
from typing import Callable

from . import _checks

try:  # Kept optional at import so that ``import voxcol`` works without usd-core.
    from pxr import Sdf, Tf, Usd
except ImportError:  # pragma: no cover - exercised only without usd-core
    Usd = None

__all__ = ["UsdFile", "OutputError", "USD_EXTENSIONS", "AUTOSAVE_BYTES"]

#: Accepted output extensions and the format the temporary file is written in: a
#: ``.usd`` target is written as crate, the compact binary USD picks for ``.usd`` too.
USD_EXTENSIONS = {".usd": ".usdc", ".usda": ".usda", ".usdc": ".usdc"}

#: Unsaved time-sample data [bytes] after which a crate stage is saved to its temporary
#: file. A crate save hands the saved samples' values to the file (pxr keeps ~64 bytes
#: of index a sample), so a long run holds about this much instead of the whole
#: animation (a 10 000-frame run of a 5k-point surface would keep ~2 GB). Each save rewrites every time-sampled
#: attribute's sample index (8 bytes per sample so far) without reclaiming the old one:
#: saving less often wastes less file, more often holds less memory; at 16 MiB a
#: 10 000-frame run of two small bodies (148 surface points) grew its file by 3.6 %.
AUTOSAVE_BYTES = 16 * 2**20


class OutputError(OSError):
    """An output file could not be written (disk full, file too large, I/O error); the
    message is one line naming the path. The temporary file is gone and a previous
    file at the path is left as it was."""


def _tf_reason(error) -> str:
    """The first message of a pxr Tf error (its text lists every error site on its own
    lines), for a one-line report."""
    found = re.search(r" : '(.*?)'\s*(?:\n|$)", str(error))
    if found:
        return found.group(1).strip()
    lines = [line.strip() for line in str(error).splitlines() if line.strip()]
    return lines[0] if lines else type(error).__name__


def _require_pxr():
    if Usd is None:
        raise ImportError("voxcol.usd_writer needs usd-core (pip install usd-core)")


class UsdFile:
    """A USD stage in a temporary file next to its target, renamed into place on close.

    The stage lives in a temporary file ``.<file name>.tmp-<pid><.usdc|.usda>`` next to
    the target until ``close()``, which saves it and renames it onto ``path`` with
    ``os.replace`` (atomic on one file system): readers see either the previous file
    or the whole new one. ``abort()`` deletes the temporary file and leaves ``path``
    alone. A save that fails (disk full, file too large) does the same and raises
    ``OutputError``; the object is then closed. As a context manager it closes on
    leaving the block, also on an exception (KeyboardInterrupt included), keeping the
    frames written so far, unless ``abort()`` was called or no frame was written yet
    (then an existing file at ``path`` is left as it was). Garbage-collected while
    open, it closes with a ResourceWarning if it holds frames, else aborts. Problems
    with the path (extension, missing or read-only directory) raise before the stage
    is created.

    A subclass calls ``_set_path`` first, then ``_create_stage`` with a function that
    authors the stage's static content; it appends the time codes it writes to
    ``_frames`` and reports the bytes of each frame's samples to ``_authored``, which
    saves crate output every ``autosave_bytes``.
    """

    # -- set-up -------------------------------------------------------------------
    def _set_path(self, path) -> str:
        """Set ``path`` (absolute) and return its extension; ValueError if it is not USD."""
        self.path = os.path.abspath(os.fspath(path))
        ext = os.path.splitext(self.path)[1].lower()
        if ext not in USD_EXTENSIONS:
            raise ValueError(f"USD output {self.path!r} must end in .usd, .usda or .usdc, got {ext or 'no extension'!r}")
        return ext

    def _create_stage(self, ext: str, autosave_bytes: int | None, author: Callable[[], None]):
        """Check the directory, create the stage in the temporary file, run ``author()``
        on it and save; on any failure the temporary file is removed again."""
        directory = os.path.dirname(self.path)
        if not os.path.isdir(directory):
            raise OSError(f"cannot write USD output {self.path!r}: directory {directory!r} does not exist")
        if not os.access(directory, os.W_OK | os.X_OK):
            raise OSError(f"cannot write USD output {self.path!r}: directory {directory!r} is not writable")
        if os.path.isdir(self.path):
            raise OSError(f"cannot write USD output {self.path!r}: it is a directory")
        base = os.path.basename(self.path)
        self.temp_path = os.path.join(directory, f".{base}.tmp-{os.getpid()}{USD_EXTENSIONS[ext]}")

        self._frames: list[int] = []
        self._autosave = None if ext == ".usda" or autosave_bytes is None else _checks.positive(
            "autosave_bytes", autosave_bytes)
        self._unsaved = 0  # [bytes] of time samples authored since the last save
        self._closed = False
        self._aborted = False
        try:
            self._stage = Usd.Stage.CreateNew(self.temp_path)
        except Tf.ErrorException as e:
            raise OutputError(f"cannot create USD output {self.path!r} (temporary file {self.temp_path!r}): "
                              f"{_tf_reason(e)}") from None
        try:
            author()
            # Saving now proves the directory takes files (os.access can be wrong, e.g.
            # for root or on network mounts) before the run spends any time.
            self._save()
        except BaseException:
            self._closed = True
            self._discard_temp()
            raise

    # -- public -------------------------------------------------------------------
    @property
    def frames(self) -> list[int]:
        """Frame indices written so far, in the order written."""
        return list(self._frames)

    def flush(self):
        """Save the frames so far to the temporary file (not to ``path``).

        Crate (.usd/.usdc) saves append what changed, about 1 ms a frame of 5k points;
        a .usda save rewrites the whole text, so flush those rarely.
        """
        self._check_open()
        self._save()

    def close(self):
        """Save and move the file into place at ``path``. A second call does nothing.
        OutputError if the file cannot be completed (the temporary file is removed and
        ``path`` left as it was)."""
        if self._closed:
            return
        self._save()
        self._closed = True
        self._stage = None  # drops the layer, so no open handle keeps the temp name
        try:
            # fsync before the rename: after a power cut the target is old or complete,
            # never a renamed but empty file.
            fd = os.open(self.temp_path, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
            os.replace(self.temp_path, self.path)
        except OSError as e:
            self._aborted = True
            self._discard_temp()
            raise OutputError(f"cannot write USD output {self.path!r}: {e.strerror or e}") from None
        try:
            dfd = os.open(os.path.dirname(self.path), os.O_RDONLY)
            try:
                os.fsync(dfd)
            finally:
                os.close(dfd)
        except OSError:  # pragma: no cover - directories cannot be opened on some systems
            pass
        # A layer of the old file still open in this process would otherwise keep
        # showing the old content to Usd.Stage.Open(path).
        old = Sdf.Layer.Find(self.path)
        if old:
            old.Reload(force=True)

    def abort(self):
        """Drop everything written: remove the temporary file, leave ``path`` untouched."""
        if self._closed:
            return
        self._closed = True
        self._aborted = True
        self._stage = None
        self._discard_temp()

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        # Closing also on an exception is deliberate: an interrupted run keeps a
        # valid file with the frames it finished. A run that fails before its first
        # frame has nothing to keep and must not replace the previous file.
        if exc_type is not None and not self._frames:
            self.abort()
        else:
            self.close()
        return False

    def __del__(self):
        # Dropped without close()/abort(): keep finished frames rather than lose them,
        # but say so, since the caller probably meant to close explicitly.
        try:
            if getattr(self, "_closed", True):
                return
            if self._frames:
                warnings.warn(f"{type(self).__name__} for {self.path!r} was not closed; closing it now",
                              ResourceWarning, stacklevel=2)
                self.close()
            else:
                self.abort()
        except Exception:
            pass

    # -- internals ----------------------------------------------------------------
    def _check_open(self):
        if self._closed:
            raise RuntimeError(f"{type(self).__name__} for {self.path!r} is already "
                               f"{'aborted' if self._aborted else 'closed'}")

    def _authored(self, nbytes: int):
        """Count ``nbytes`` of new time samples; save crate output once enough are unsaved."""
        self._unsaved += nbytes
        if self._autosave is not None and self._unsaved >= self._autosave:
            self._save()

    def _save(self):
        try:
            self._stage.GetRootLayer().Save()
        except Tf.ErrorException as e:
            # Nothing more can be written: drop the partial temporary file, keep ``path``.
            self._closed = self._aborted = True
            self._discard_temp()
            raise OutputError(f"cannot write USD output {self.path!r}: {_tf_reason(e)}") from None
        self._unsaved = 0

    def _discard_temp(self):
        self._stage = None
        try:
            os.remove(self.temp_path)
        except FileNotFoundError:
            pass
