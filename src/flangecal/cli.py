"""The ``flangecal`` command line: a thin shell over the library.

Every module in :mod:`flangecal.commands` is one subcommand; it defines ``register(subparsers)``
which adds its parser and sets ``func(args) -> int``. Known failures (:class:`FlangecalError`)
become one sentence on stderr and a non-zero exit status. Anything else is a bug in flangecal:
it is reported in one sentence too, with exit status 70 (``EX_SOFTWARE``); ``--verbose`` shows
its traceback for a bug report. Nothing is half-written either way (outputs are atomic).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import pkgutil
import sys

from . import __version__, commands
from .errors import FlangecalError

log = logging.getLogger("flangecal")

#: exit status of an unexpected exception (BSD sysexits ``EX_SOFTWARE``)
INTERNAL_ERROR_EXIT = 70


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are one sentence on stderr (exit status 2), like
    every other flangecal error, instead of the usage block followed by the error."""

    def error(self, message: str):  # noqa: D102 - argparse's hook
        self.exit(2, f"{self.prog}: error: {message}; see '{self.prog} --help'.\n")


class _WarningFormatter(logging.Formatter):
    """Log lines as they are, warnings with the prefix of the command's other warnings
    (``flangecal calibrate: warning: ...``)."""

    def __init__(self, prog: str):
        super().__init__("%(message)s")
        self.prog = prog

    def format(self, record: logging.LogRecord) -> str:
        text = super().format(record)
        if record.levelno >= logging.WARNING:
            return f"{self.prog}: warning: {text}"
        return text


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="flangecal",
        description="Dual-robot hand-eye calibration from the robot's own mounting flange.")
    parser.add_argument("--version", action="version", version=f"flangecal {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="more log output on stderr")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        if info.name.startswith("_"):
            continue
        importlib.import_module(f"{commands.__name__}.{info.name}").register(sub)
    for command in sub.choices.values():
        # also after the command (``flangecal calibrate s.yaml -v``); absent there, the value
        # before the command stands
        command.add_argument("-v", "--verbose", action="store_true", default=argparse.SUPPRESS,
                             help="more log output on stderr (and the traceback of an "
                                  "internal error)")
    parser.set_defaults(_subparsers=sub.choices)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args, unknown = parser.parse_known_args(argv)
    if unknown:  # reported by the subcommand's parser: "flangecal calibrate: error: ..."
        owner = args._subparsers.get(getattr(args, "command", None) or "", parser)
        owner.error(f"unrecognized arguments: {' '.join(unknown)}")
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(_WarningFormatter(f"flangecal {getattr(args, 'command', None) or ''}"
                                           .strip()))
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        handlers=[handler])
    if not getattr(args, "func", None):
        parser.print_help(sys.stderr)
        return 2
    try:
        return int(args.func(args) or 0)
    except FlangecalError as exc:
        print(f"flangecal {args.command}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("flangecal: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # a bug: say so plainly; the traceback only on request
        if args.verbose:
            raise
        print(f"flangecal {args.command}: internal error ({type(exc).__name__}: {exc}); this is a "
              "bug in flangecal, not in your data - rerun with --verbose for the traceback and "
              "please report it.", file=sys.stderr)
        return INTERNAL_ERROR_EXIT


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
