"""The marl-ems command line: each verb (rollout, evaluate, train, ...) calls one library
function; build_parser() is also what the docs' CLI reference is generated from.

One module per verb (marl_ems/cli/VERB.py: its add_parser(sub) and its run(args)); here
main(), the parser and what every verb shares: errors as one line, SIGTERM as Ctrl-C
(marl_ems.cli.sigterm), a reader of stdout that went away (``| head``), negative values."""

from __future__ import annotations

import argparse
import os
import sys
import traceback
import warnings
from collections.abc import Sequence

from marl_ems.cli import (
    audit,
    bench,
    card,
    clone,
    evaluate,
    reproduce,
    rollout,
    timespace,
    train,
    tune,
)
from marl_ems.cli.common import ArgumentParser, finite_float
from marl_ems.cli.sigterm import interrupted_by, interrupted_status, sigterm_as_interrupt
from marl_ems.errors import MarlEmsWarning, is_user_error

__all__ = ["EXIT_BROKEN_PIPE", "build_parser", "finite_float", "is_user_error", "main"]

# The verbs' handlers, by the names the module had before it was a package (tests replace one).
cmd_rollout = rollout.run
cmd_evaluate = evaluate.run
cmd_train = train.run
cmd_tune = tune.run
cmd_audit = audit.run
cmd_clone = clone.run
cmd_reproduce = reproduce.run
cmd_card = card.run
cmd_timespace = timespace.run
cmd_bench = bench.run


DESCRIPTION = (
    "CAVs (and traffic signals) learning to clear a corridor for an emergency vehicle, in "
    "real SUMO: run one episode, sweep controllers over start settings, train and tune "
    "policies, write model cards and reproduce the paper's figures."
)

EPILOG = """examples:
  marl-ems rollout --scenario paper_1x1 --x-a 1 --d 16 --controller shockwave
  marl-ems evaluate --scenario paper_1x2 --controllers idle,shockwave,oracle --seeds 5
  marl-ems train --scenario paper_1x2 --seed 0 --out runs/paper_1x2_s0
  marl-ems reproduce --quick

'marl-ems COMMAND --help' shows each command's options and examples."""


def build_parser() -> argparse.ArgumentParser:
    from marl_ems import __version__
    from marl_ems.versions import SUMO_VERSION

    p = ArgumentParser(prog="marl-ems", description=DESCRIPTION, epilog=EPILOG)
    p.add_argument("--version", action="version",
                   version=f"%(prog)s {__version__} (SUMO {SUMO_VERSION})",
                   help="print the version of marl-ems (and of the SUMO it pins) and exit")  # fmt: skip
    p.add_argument("--debug", action="store_true",
                   help="show the traceback of an error (also MARL_EMS_DEBUG=1)")  # fmt: skip
    sub = p.add_subparsers(title="commands", dest="command", required=True, metavar="COMMAND")

    # Each verb's arguments come from its module; its handler is looked up here, by the
    # name marl_ems.cli exports (cmd_VERB), when the parser is built.
    rollout.add_parser(sub).set_defaults(func=cmd_rollout)
    evaluate.add_parser(sub).set_defaults(func=cmd_evaluate)
    train.add_parser(sub).set_defaults(func=cmd_train)
    tune.add_parser(sub).set_defaults(func=cmd_tune)
    audit.add_parser(sub).set_defaults(func=cmd_audit)
    clone.add_parser(sub).set_defaults(func=cmd_clone)
    reproduce.add_parser(sub).set_defaults(func=cmd_reproduce)
    card.add_parser(sub).set_defaults(func=cmd_card)
    timespace.add_parser(sub).set_defaults(func=cmd_timespace)
    bench.add_parser(sub).set_defaults(func=cmd_bench)
    return p


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    if issubclass(category, MarlEmsWarning):
        print(f"marl-ems: warning: {message}", file=file or sys.stderr)
    else:
        _default_showwarning(message, category, filename, lineno, file, line)


_default_showwarning = warnings.showwarning


EXIT_BROKEN_PIPE = 141  # 128 + SIGPIPE: what a shell reports for a Unix tool stopped so


def _reader_gone() -> bool:
    """After a BrokenPipeError: whether the reader of stdout (or stderr) has gone away, as in
    ``marl-ems ... | head -3``, rather than a pipe of our own (a worker's). Those streams are
    then pointed at os.devnull, so that nothing else written to them fails, the interpreter's
    flush at exit included (Python's documented recipe for SIGPIPE)."""
    try:
        import select

        poll = select.poll()
        fds = {sys.stdout.fileno(), sys.stderr.fileno()}
        for fd in fds:
            poll.register(fd, select.POLLOUT)
        gone = {fd for fd, ev in poll.poll(0) if ev & (select.POLLERR | select.POLLHUP)}
    except (AttributeError, OSError, ValueError):  # no poll (Windows), or no real descriptors
        return True
    devnull = os.open(os.devnull, os.O_WRONLY)
    for fd in gone:
        os.dup2(devnull, fd)
    os.close(devnull)
    return bool(gone)


def _flush_stdout() -> None:
    """Flush stdout now, so that a reader that went away is seen here, not at exit."""
    try:
        sys.stdout.flush()
    except BrokenPipeError:
        if not _reader_gone():
            raise
        raise SystemExit(EXIT_BROKEN_PIPE) from None


# Options whose value may start with '-' (a negative x_a): argparse takes "-191,8.5" for an
# option, so "--grid -191,8.5" is read as "--grid=-191,8.5".
NEGATIVE_VALUE_OPTIONS = ("--grid", "--x-a", "--d")


def _join_negative_values(argv: Sequence[str]) -> list[str]:
    """``--grid -191,8.5`` as ``--grid=-191,8.5`` (and the same for --x-a and --d)."""
    out: list[str] = []
    it = iter(argv)
    for a in it:
        if a in NEGATIVE_VALUE_OPTIONS:
            nxt = next(it, None)
            # a negative number: -5, -191,8.5, -.5 (never an option: those start with --)
            if nxt is not None and len(nxt) > 1 and nxt[0] == "-" and nxt[1] in "0123456789.":
                out.append(f"{a}={nxt}")
                continue
            out.append(a)
            if nxt is not None:
                out.append(nxt)
            continue
        out.append(a)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    argv = _join_negative_values(sys.argv[1:] if argv is None else argv)
    try:
        args = parser.parse_args(argv)
    except SystemExit:  # --help, --version, a usage error: printed already
        _flush_stdout()
        raise
    debug = args.debug or os.environ.get("MARL_EMS_DEBUG", "") not in ("", "0")
    warnings.showwarning = _show_warning
    with sigterm_as_interrupt():
        return _run(args, debug)


def _run(args: argparse.Namespace, debug: bool) -> int:
    try:
        rc = args.func(args)
        _flush_stdout()
        return rc
    except KeyboardInterrupt as e:  # evaluate's says how many rows were kept
        if debug:
            traceback.print_exc()
        print(
            f"marl-ems: interrupted{interrupted_by(e)}{f': {e}' if str(e) else ''}", file=sys.stderr
        )
        return interrupted_status(e)
    except Exception as e:
        if isinstance(e, BrokenPipeError) and _reader_gone():
            return EXIT_BROKEN_PIPE  # stop quietly, as Unix tools do
        if not is_user_error(e):
            raise
        if debug:
            traceback.print_exc()
        msg = str(e) or type(e).__name__
        if not debug:  # a worker's traceback travels in its WorkerError's message
            head, sep, _ = msg.partition("\nTraceback (most recent call last):")
            msg = head.rstrip() + (" (the worker's traceback: --debug)" if sep else "")
        if isinstance(e, OSError) and e.filename and str(e.filename) not in msg:
            msg = f"{e.filename}: {msg}"
        print(f"marl-ems: error: {msg}", file=sys.stderr)
        return 2
