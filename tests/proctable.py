"""The process table read from /proc, for tests that check no worker or SUMO is left behind
(one place: four test files each had their own reader)."""

from __future__ import annotations

from pathlib import Path


def stat(pid: int) -> list[str] | None:
    """Fields of /proc/PID/stat after the command name (state, ppid, pgrp, session, ...);
    None for a process that is gone."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (FileNotFoundError, ProcessLookupError):
        return None
    except OSError:
        return None


def alive(pid: int) -> bool:
    st = stat(pid)
    return st is not None and st[0] not in ("Z", "X")  # a zombie runs nothing


def _living() -> dict[int, list[str]]:
    out = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit() and (st := stat(int(d.name))) and st[0] not in ("Z", "X"):
            out[int(d.name)] = st
    return out


def children(pid: int, descendants: bool = False) -> list[int]:
    """Living children of ``pid`` (ppid is the second field), or all its descendants."""
    table = _living()
    out, todo = [], [pid]
    while todo:
        parent = todo.pop()
        kids = [p for p, st in table.items() if int(st[1]) == parent]
        out += kids
        if descendants:
            todo += kids
    return out


def in_group(pgid: int) -> list[int]:
    """Living processes of process group ``pgid``."""
    return [p for p, st in _living().items() if int(st[2]) == pgid]


def in_session(sid: int) -> list[str]:
    """Living processes of session ``sid``, as 'pid command line'."""
    out = []
    for p, st in _living().items():
        if int(st[3]) == sid:
            try:
                cmd = (
                    Path(f"/proc/{p}/cmdline")
                    .read_bytes()
                    .replace(b"\0", b" ")
                    .decode(errors="replace")
                )
            except OSError:
                cmd = "?"
            out.append(f"{p} {cmd}")
    return out


def descendants(pid: int) -> list[int]:
    return children(pid, descendants=True)
