"""Results files: a sweep's episodes.csv (its key and info columns, rows written and read back),
manifests and checksums, written whole or not at all with the modes the umask gives, and the
lock that lets one sweep at a time write a results folder.

The lowest layer of evaluation: the local pool, the Ray backend, training and analysis read and
write results through this module; it imports nothing of the project but the scenario config
and the warnings (marl_ems.errors).
"""

from __future__ import annotations

import contextlib
import csv
import fcntl
import hashlib
import io
import json
import math
import os
import re
import sys
import tempfile
from collections.abc import Iterable
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from marl_ems.config import ScenarioConfig
from marl_ems.errors import warn

KEY_COLUMNS = ("scenario", "controller", "setting", "x_a_req", "d_req", "seed")
INFO_COLUMNS = ("x_a", "d", "sumo_seed", "steps")


class ResultsError(ValueError):
    """A results folder that cannot be used as it is (corrupt rows or manifest)."""


def key_columns(cfg: ScenarioConfig) -> tuple[str, ...]:
    """A row's key columns: KEY_COLUMNS, and ``signal_controller`` where signals are agents."""
    return (*KEY_COLUMNS, "signal_controller") if cfg.signals.agents else KEY_COLUMNS


def config_hash(cfg: ScenarioConfig) -> str:
    """The scenario's identity for results: every key but evaluation.test (a list of settings
    to sweep, which changes no episode), so that adding a test set keeps older results."""
    d = cfg.to_dict()
    d.get("evaluation", {}).pop("test", None)
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


# --- atomic files ------------------------------------------------------------------------


def umask_mode(directory: bool = False) -> int:
    """The mode open() or mkdir() would give a new file (0o666) or folder (0o777) under the
    process's umask (mkstemp and mkdtemp give 0600 and 0700 whatever the umask)."""
    try:  # Linux >= 4.7 reports the umask without changing it (os.umask sets it to read it)
        with open("/proc/self/status", encoding="ascii") as fh:
            mask = next(int(ln.split()[1], 8) for ln in fh if ln.startswith("Umask:"))
    except (OSError, StopIteration, ValueError, IndexError):
        mask = os.umask(0o022)
        os.umask(mask)
    return (0o777 if directory else 0o666) & ~mask


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``path`` whole or not at all (a temp file renamed over it), with the umask's mode."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        os.fchmod(fd, umask_mode())
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


# --- checksums: SHA256SUMS (bundles, RLlib checkpoints) and .sha256 (SB3 checkpoints) -----


def file_sha256(path: Path) -> str:
    """The SHA-256 of a file's bytes, hex."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 16), b""):
            h.update(chunk)
    return h.hexdigest()


def sums_text(folder: Path, names: Iterable[str] | None = None) -> str:
    """A SHA256SUMS of ``names`` in ``folder`` (None: every file below it but SHA256SUMS),
    ``<sha256>  <path relative to folder>`` per line, as sha256sum writes it."""
    if names is None:
        names = sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*")
                       if p.is_file() and p.name != "SHA256SUMS")  # fmt: skip
    return "".join(f"{file_sha256(folder / n)}  {n}\n" for n in names)


def read_sums(path: Path) -> dict[str, str]:
    """A SHA256SUMS as {file name: hex digest}; ValueError naming the file and the first
    malformed line (callers say what that makes of their bundle or checkpoint)."""
    try:
        text = path.read_text(encoding="ascii")
    except (OSError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: cannot be read ({e})") from None
    out = {}
    for i, line in enumerate(text.splitlines(), 1):
        digest, sep, name = line.partition("  ")
        if not sep or len(digest) != 64 or any(c not in "0123456789abcdef" for c in digest):
            raise ValueError(f"{path}: line {i} is not '<sha256>  <file>'")
        out[name.strip()] = digest
    return out


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return "nan" if math.isnan(v) else repr(v)
    return str(v)


def rows_to_csv(rows: list[dict[str, Any]], columns: list[str]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    for r in rows:
        w.writerow([_fmt(r.get(c, math.nan)) for c in columns])
    return buf.getvalue()


def _parse_value(v: str) -> Any:
    if v in ("True", "False"):
        return v == "True"
    if v == "":
        return math.nan
    try:
        return int(v)
    except ValueError:
        return float(v)  # ValueError for anything else: a corrupt field


def read_rows(path: Path) -> list[dict[str, Any]]:
    """Rows of an episodes.csv, numbers parsed (analysis reads results through this).

    Every row of the project's CSVs ends with a newline, so a last line without one was cut
    during a write: it is dropped with a warning (a rerun of the sweep recomputes it). Any
    other malformed row is a ResultsError naming the file and the line."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise ResultsError(f"{path}: not a text CSV file ({e})") from None
    if text and not text.endswith("\n"):
        cut = text.rfind("\n") + 1
        lineno = text.count("\n", 0, cut) + 1
        warn(
            f"{path}: line {lineno} is incomplete (cut during a write?) and is dropped: "
            f"{text[cut:][:60]!r}"
        )
        text = text[:cut]
    reader = csv.reader(io.StringIO(text, newline=""))
    header = next(reader, None)
    if header is None:
        return []
    out = []
    for fields in reader:
        if not fields:
            continue  # a blank line
        where = f"{path}, line {reader.line_num}"
        if len(fields) != len(header):
            raise ResultsError(
                f"{where}: {len(fields)} fields where the header has {len(header)} (a corrupt "
                "row: restore the file or delete it and rerun)"
            )
        d: dict[str, Any] = {}
        for k, v in zip(header, fields, strict=True):
            if k in ("scenario", "controller", "signal_controller"):
                d[k] = v
                continue
            try:
                d[k] = _parse_value(v)
            except ValueError:
                raise ResultsError(f"{where}: column {k} holds {v!r}, not a number") from None
        out.append(d)
    return out


def columns(rows: Iterable[dict[str, Any]]) -> list[str]:
    rows = list(rows)
    keys = KEY_COLUMNS
    if any("signal_controller" in r for r in rows):  # after the controller, in the key
        keys = (*KEY_COLUMNS[:2], "signal_controller", *KEY_COLUMNS[2:])
    cols = list(keys + INFO_COLUMNS)
    extra = sorted({k for r in rows for k in r} - set(cols))
    return cols + extra


def sort_key(r: dict[str, Any]) -> tuple:
    return (r["controller"], r.get("signal_controller", ""), int(r["setting"]), int(r["seed"]))


def save_trajectory(out_dir: Path, row: dict[str, Any], traj: dict) -> None:
    """Write the trajectories of a row's episode atomically (by the driver: on a cluster,
    the workers' disks are not its disk)."""
    name = row["controller"]
    if row.get("signal_controller"):
        name = f"{name}+{row['signal_controller']}"
    path = trajectory_path(out_dir, name, row["setting"], row["seed"])
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".npz", dir=path.parent)
    try:
        os.fchmod(fd, umask_mode())
        os.close(fd)
        np.savez_compressed(tmp, x_a=row["x_a"], d=row["d"], controller=row["controller"], **traj)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def trajectory_path(out_dir: Path, controller: str, setting: int, seed: int) -> Path:
    """Where a sweep saves the corridor trajectories of one (controller, setting, seed)."""
    safe = "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in controller)
    return Path(out_dir) / "trajectories" / f"{safe}_set{setting}_seed{seed}.npz"


@contextlib.contextmanager
def results_lock(out_dir: Path):
    """Hold ``flock`` on ``out_dir/.lock`` (waiting, with a message, while another evaluate
    holds it), so two sweeps into one folder add their rows instead of replacing them."""
    lock_path = out_dir / ".lock"
    fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, umask_mode())
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "?"
            print(f"{out_dir} is being written by another evaluate (pid {holder}); waiting for "
                  "it to finish", file=sys.stderr, flush=True)  # fmt: skip
            fcntl.flock(fd, fcntl.LOCK_EX)
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield
    finally:
        os.close(fd)  # releases the lock


def sweep_summary(csv_path: Path) -> str:
    """Mean T_ev, T_cav and q per controller (per controller and signal controller where
    signals are agents, with the cross street's delay): a few lines for the terminal."""
    rows = read_rows(csv_path)
    by: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        name = r["controller"]
        if r.get("signal_controller"):
            name = f"{name} + {r['signal_controller']}"
        by.setdefault(name, []).append(r)
    signals = any("cross_delay" in r for r in rows)

    def mean(vals: list[float]) -> float:
        v = [x for x in vals if isinstance(x, float | int) and not math.isnan(x)]
        return sum(v) / len(v) if v else math.nan

    width = max([12, *(len(c) for c in by)])
    head = (f"{'controller':{width}s} {'rows':>5s} {'T_ev (s)':>9s} {'T_cav (s)':>10s} "
            f"{'q (veh/h)':>10s} {'collisions':>10s}")  # fmt: skip
    lines = [head + (f" {'cross delay (veh s)':>20s}" if signals else "")]
    for c, rs in by.items():
        line = (
            f"{c:{width}s} {len(rs):5d} {mean([r['T_ev'] for r in rs]):9.2f} "
            f"{mean([r['T_cav'] for r in rs]):10.2f} {mean([r.get('q', math.nan) for r in rs]):10.0f} "
            f"{sum(r.get('collisions', 0) or 0 for r in rs if isinstance(r.get('collisions'), int)):10d}"
        )
        if signals:
            line += f" {mean([r.get('cross_delay', math.nan) for r in rs]):20.0f}"
        lines.append(line)
    return "\n".join(lines)


# --- the columns' registry ---------------------------------------------------------------


class Column(NamedTuple):
    """What an episodes.csv column holds: its unit ("" for none), its meaning, and the group
    (a key of COLUMN_GROUPS) the reference page lists it under."""

    unit: str
    meaning: str
    group: str


# group -> its title on the reference page, in episodes.csv's order: the key, then what the
# episode was, then the metrics (marl_ems.metrics.episode_metrics, the oracle's analytic rows a
# subset), the signal columns of scenarios with signal agents, and the penetration sweep's.
COLUMN_GROUPS: dict[str, str] = {
    "key": "Key (one row per scenario x controller x setting x seed)",
    "info": "What ran",
    "metrics": "Metrics",
    "signals": "Signal agents (scenarios with signals.agents, all signals added up)",
    "penetration": "Penetration sweeps (marl-ems evaluate --penetration)",
}

# Every column a sweep writes (a test checks real sweeps against it), grouped and ordered as
# the reference page lists them. "{k}" stands for an intersection's number (1 .. intersections).
COLUMNS: dict[str, Column] = {
    "scenario": Column("", "the scenario's name", "key"),
    "controller": Column(
        "", "the CAVs' controller: idle, shockwave, platoon_split, oracle or rl:PATH", "key"
    ),
    "signal_controller": Column(
        "",
        "scenarios with signal agents only: the tls_* agents' controller (fixed, preempt, "
        "max_pressure or rl:PATH)",
        "key",
    ),
    "setting": Column("", "index of the (x_a, d) setting in the sweep's grid, from 0", "key"),
    "x_a_req": Column(
        "m", "x_a as requested by the grid (CAV, left lane, upstream of stop line 1)", "key"
    ),
    "d_req": Column("m", "d as requested by the grid (EMS vehicle, right lane)", "key"),
    "seed": Column("", "seed index 0 .. seeds-1 (the SUMO seed derives from it)", "key"),
    "x_a": Column(
        "m", "x_a as placed (equal to the request; a placed CAV's lane queue shifts)", "info"
    ),
    "d": Column("m", "d as placed", "info"),
    "sumo_seed": Column(
        "",
        "SUMO's --seed, from evaluation.base_seed, setting and seed index (-1: the analytic "
        "oracle)",
        "info",
    ),
    "steps": Column("steps", "env steps run (evaluation.episode_steps; 0: the oracle)", "info"),
    "T_ev": Column(
        "s",
        "EMS travel time: t0 to entering the road after the last corridor intersection; nan if "
        "it did not within the window",
        "metrics",
    ),
    "T_cav": Column("s", "the same for cav_0", "metrics"),
    "ems_passed": Column(
        "", "True if the EMS vehicle passed the last intersection in the window", "metrics"
    ),
    "cav_passed": Column("", "True if cav_0 did", "metrics"),
    "T_ev_c": Column(
        "s",
        "T_ev censored: the window's end where the EMS vehicle did not pass (a lower bound, so "
        "averages cannot gain from a stuck vehicle)",
        "metrics",
    ),
    "T_cav_c": Column("s", "T_cav censored the same way", "metrics"),
    "T_ev_{k}": Column(
        "s", "t0 to the EMS vehicle entering the road after intersection k", "metrics"
    ),
    "T_cav_{k}": Column(
        "s", "the same for cav_0 (nan if it started past intersection k)", "metrics"
    ),
    "q_{k}": Column(
        "veh/h per lane",
        "throughput q = N / sum(h_i) at intersection k (paper Eq. 3): vehicles crossing its "
        "stop line after the EMS vehicle in the same green, from the stop-line loops",
        "metrics",
    ),
    "N_{k}": Column(
        "veh", "N of q_k: vehicles that crossed after the EMS vehicle in that green", "metrics"
    ),
    "q": Column(
        "veh/h per lane", "q_k at the corridor's last intersection (the headline)", "metrics"
    ),
    "human_tt": Column(
        "s",
        "mean travel time of the human vehicles that entered and left within the window",
        "metrics",
    ),
    "human_delay": Column(
        "s", "their mean delay: travel time minus route length / speed limit", "metrics"
    ),
    "humans_done": Column(
        "veh", "human vehicles that entered and left within the window", "metrics"
    ),
    "humans_open": Column(
        "veh", "human vehicles still in the network at the window's end", "metrics"
    ),
    "ems_stops": Column(
        "", "times the EMS vehicle came to a stop (below 0.1 m/s) after moving", "metrics"
    ),
    "ems_lane_changes": Column("", "lane changes of the EMS vehicle", "metrics"),
    "collisions": Column("", "collisions reported by SUMO, each pair of vehicles once", "metrics"),
    "hard_brakes": Column(
        "steps",
        "steps in which the EMS vehicle or a CAV braked harder than the vTypes' decel (SUMO's "
        "emergency braking)",
        "metrics",
    ),
    "teleports": Column("", "SUMO teleports (teleporting is off: 0)", "metrics"),
    "cross_delay": Column(
        "veh s",
        "the cross street's stopped delay: time its vehicles spend below 5 km/h (step length x "
        "cross_queue)",
        "signals",
    ),
    "cross_queue": Column(
        "veh steps",
        "halting vehicles on the cross street's approaches, summed over steps",
        "signals",
    ),
    "queue": Column(
        "veh steps", "halting vehicles on every approach, summed over steps", "signals"
    ),
    "preemptions": Column("", "early_greens + green_extensions", "signals"),
    "early_greens": Column(
        "",
        "advances out of the other street's green before its plan end with the EMS vehicle in "
        "range",
        "signals",
    ),
    "green_extensions": Column(
        "", "corridor greens kept past the plan's with the EMS vehicle in range", "signals"
    ),
    "advances": Column("", "phase advances applied", "signals"),
    "refused_advances": Column("", "advances refused during a minimum green", "signals"),
    "forced_advances": Column("", "greens the env ended at signals.max_green", "signals"),
    "penetration": Column("", "the CAV penetration rate p of the row's sweep", "penetration"),
    "cav_overflow": Column(
        "veh",
        "vehicles drawn as CAVs that found no free agent slot and drove as humans",
        "penetration",
    ),
}


def column_spec(column: str) -> Column | None:
    """The registry's entry of an episodes.csv column (``T_ev_2`` is ``T_ev_{k}``'s), or None
    where it has none."""
    if column in COLUMNS:
        return COLUMNS[column]
    for pattern, spec in COLUMNS.items():
        if "{k}" in pattern:
            rx = re.escape(pattern).replace(re.escape("{k}"), r"[1-9][0-9]*")
            if re.fullmatch(rx, column):
                return spec
    return None
