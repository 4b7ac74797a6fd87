"""The ``flangecal`` command line: a thin shell over the library.

Every module in :mod:`flangecal.commands` is one subcommand; it defines ``register(subparsers)``
which adds its parser and sets ``func(args) -> int``. Known failures (:class:`FlangecalError`)
become one sentence on stderr and a non-zero exit status; so does an :class:`OSError` from a
system call that no reader or writer turned into a :class:`~flangecal.errors.FileSystemError`
(exit status 74, ``EX_IOERR``: disk full, permissions, ...). Anything else is a bug in
flangecal: it is reported in one sentence too, with exit status 70 (``EX_SOFTWARE``);
``--verbose`` shows its traceback for a bug report. Nothing is half-written either way (outputs
are atomic).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import logging
import os
import pkgutil
import sys

from . import __version__, commands
from .errors import FileSystemError, FlangecalError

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


def _os_error_sentence(exc: OSError) -> str:
    """An OSError that escaped every reader and writer, as one sentence naming its path(s)."""
    reason = exc.strerror or str(exc)
    if exc.filename is not None and exc.filename2 is not None:
        return f"cannot move '{exc.filename}' to '{exc.filename2}': {reason}."
    if exc.filename is not None:
        return f"cannot access '{exc.filename}': {reason}."
    return f"a file system operation failed: {reason}."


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
    except BrokenPipeError:
        # the reader of stdout went away (``| head``): nothing to say to it, nor on exit
        with contextlib.suppress(OSError):
            sys.stdout = open(os.devnull, "w")
        return 141  # 128 + SIGPIPE, as a shell reports a command killed by it
    except Exception as exc:  # a bug: say so plainly; the traceback only on request
        if isinstance(exc, OSError) and exc.errno is not None:
            # an I/O refusal no reader or writer turned into its own sentence: the file system's
            # problem (disk full, permissions, ...), not a bug; a bare OSError() without an errno
            # is no system call's and stays one
            if args.verbose:
                log.debug("the file system refused an operation", exc_info=True)
            print(f"flangecal {args.command}: error: {_os_error_sentence(exc)}", file=sys.stderr)
            return FileSystemError.exit_code
        if args.verbose:
            raise
        print(f"flangecal {args.command}: internal error ({type(exc).__name__}: {exc}); this is a "
              "bug in flangecal, not in your data - rerun with --verbose for the traceback and "
              "please report it.", file=sys.stderr)
        return INTERNAL_ERROR_EXIT


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
