"""SUMO's ``--error-log`` of one simulation, kept out of the temp folder, and the C++ stderr
caught while libsumo starts: where the adapter's error messages find SUMO's own words."""

from __future__ import annotations

import contextlib
import os
import sys
import tempfile
import weakref
from pathlib import Path


@contextlib.contextmanager
def stderr_to(path: Path):
    """Send this process's fd 2 to ``path`` for the block. libsumo prints the reason a start
    failed to the C++ stderr and raises only "Process Error"; this is how the reason is kept."""
    sys.stderr.flush()
    saved = os.dup(2)
    with open(path, "ab") as fh:
        os.dup2(fh.fileno(), 2)
    try:
        yield
    finally:
        sys.stderr.flush()
        os.dup2(saved, 2)
        os.close(saved)


class ErrorLog:
    """SUMO's ``--error-log`` of one simulation, named in the temp folder only while SUMO opens
    it. SUMO (re)creates the file at each start or load; once a start has succeeded, a read
    descriptor of it is kept and its name unlinked, so its messages stay readable (SUMO writes
    on into the same file) and nothing is left in the temp folder, not even by a process that
    is killed (a sweep's pool worker). Where an open file cannot be unlinked (Windows) the name
    stays until release(). release(), garbage collection and interpreter exit remove what is
    left, the fast-reset state file beside it included."""

    def __init__(self) -> None:
        fd, name = tempfile.mkstemp(prefix="marl_ems_sumo_", suffix=".log")
        os.close(fd)
        self.path = Path(name)
        self.path.unlink()  # the name is reserved; a simulation never started leaves nothing
        self._fds: list[int] = []  # the descriptor held (at most one), shared with the finalizer
        self._since = 0  # where this episode's messages start in it
        weakref.finalize(self, ErrorLog._release, self.path, self._fds)

    @staticmethod
    def _close_all(fds: list[int]) -> None:
        while fds:
            with contextlib.suppress(OSError):
                os.close(fds.pop())

    @staticmethod
    def _release(path: Path, fds: list[int]) -> None:
        ErrorLog._close_all(fds)
        for p in (path, path.with_suffix(".state.xml")):
            with contextlib.suppress(OSError):
                p.unlink(missing_ok=True)

    def release(self) -> None:
        """Close and remove it (the simulation has closed; a later start makes a new one)."""
        self._release(self.path, self._fds)

    def adopt(self) -> None:
        """After a successful start or load: hold the log SUMO opened, unlink its name."""
        try:
            fd = os.open(self.path, os.O_RDONLY)
        except OSError:
            return  # no new file: SUMO writes on into the one held
        self._close_all(self._fds)
        self._fds.append(fd)
        self._since = 0
        with contextlib.suppress(OSError):
            self.path.unlink()

    def discard(self) -> None:
        """After a failed start, its messages read: the name goes."""
        with contextlib.suppress(OSError):
            self.path.unlink(missing_ok=True)

    def mark(self) -> None:
        """A new episode begins: error reports hold only its messages."""
        with contextlib.suppress(OSError):
            if self.path.exists():  # a name that could not be unlinked
                if self.path.stat().st_size:
                    self.path.write_text("")
            elif self._fds:
                self._since = os.fstat(self._fds[0]).st_size

    def read(self) -> str:
        """This episode's messages ("" if none or unreadable)."""
        try:
            if self.path.exists():  # a start that failed (or a name kept)
                return self.path.read_text(errors="replace")
            if not self._fds:
                return ""
            fd = self._fds[0]
            os.lseek(fd, self._since, os.SEEK_SET)
            chunks = []
            while chunk := os.read(fd, 1 << 16):
                chunks.append(chunk)
            return b"".join(chunks).decode(errors="replace")
        except OSError:
            return ""
