"""The ``attnimp`` command: one subcommand per stage.

Each subcommand lives in its own module of this package with a ``register(subparsers)`` function that
adds its parser and sets ``func`` (called with the parsed namespace, returning an exit code). This
package is the only place that reads argv or the environment.

Errors the user can fix (bad paths, bad fields, bad config) are raised as ``ValueError`` (or
``FileNotFoundError`` / ``FileExistsError``) by the library and printed here as one line, exit code 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from attnimp_sumo.cli.args import OneLineParser

# Modules that provide subcommands, in the order --help lists them.
SUBCOMMAND_MODULES = (
    "scenarios", "simulate", "dataset", "train", "train_scorer", "evaluate", "score", "counterfactual",
    "report", "demo", "experiment", "cosim", "bench",
    "export_branch", "export_av2",
)


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog="attnimp",
        description=(
            "Agent importance from a trajectory predictor's attention, checked against counterfactual "
            "SUMO re-simulation (Hazard et al. 2022, reproduced and extended). Run a subcommand with "
            "--help for its options; `attnimp demo` runs the whole study on the embedded default."
        ),
    )
    from attnimp_sumo import __version__

    parser.add_argument("--version", action="version", version=f"attnimp-sumo {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in SUBCOMMAND_MODULES:
        importlib.import_module(f"attnimp_sumo.cli.{name}").register(sub)
    return parser


#: Seconds between progress-bar updates when stderr is not a terminal (a log file gets a line every few
#: seconds instead of thousands of carriage-return updates); tqdm reads TQDM_MININTERVAL.
LOG_PROGRESS_SECONDS = 10


def progress_for_logs() -> None:
    """Progress bars of this process (and of the stages it starts) update every LOG_PROGRESS_SECONDS when
    stderr is not a terminal; a TQDM_MININTERVAL the user set is kept."""
    if not sys.stderr.isatty():
        import os

        os.environ.setdefault("TQDM_MININTERVAL", str(LOG_PROGRESS_SECONDS))


def main(argv: Sequence[str] | None = None) -> int:
    progress_for_logs()
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # --help, --version, or an option error (already printed as one line)
        return int(e.code or 0) if not isinstance(e.code, str) else 2
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except UnicodeError as e:  # a path or name that is not UTF-8 met a writer of UTF-8 text
        print(f"attnimp {args.command}: error: not valid UTF-8: {_unicode_context(e)}", file=sys.stderr)
        return 2
    except (ValueError, FileNotFoundError, FileExistsError) as e:
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        print(f"attnimp {args.command}: error: {msg}", file=sys.stderr)
        return 2
    except OSError as e:  # permission denied, disk full, read-only file system: the path and the OS's reason
        from attnimp_sumo.common.files import describe_os_error

        print(f"attnimp {args.command}: error: {describe_os_error(e, getattr(args, 'out', None))}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"attnimp {args.command}: interrupted", file=sys.stderr)
        return 130


def _unicode_context(e: UnicodeError) -> str:
    """The line around a UnicodeError's bad characters (at most 60 on each side), printable: bytes that
    are not UTF-8 shown as ``\\xff``."""
    obj, start = getattr(e, "object", None), int(getattr(e, "start", 0))
    if not isinstance(obj, (str, bytes)):
        return str(e)
    nl = "\n" if isinstance(obj, str) else b"\n"
    lo = max(obj.rfind(nl, 0, start) + 1, start - 60)  # type: ignore[arg-type]
    hi = obj.find(nl, start)  # type: ignore[arg-type]
    part = obj[lo:hi if 0 <= hi < start + 60 else start + 60]
    if isinstance(part, str):
        part = part.encode("utf-8", "surrogateescape") if all(
            not "\ud800" <= c < "\udc80" and not "\udd00" <= c <= "\udfff" for c in part) else part.encode(
            "utf-8", "backslashreplace")
    return part.decode("utf-8", "backslashreplace").strip()


if __name__ == "__main__":
    sys.exit(main())
