"""Subcommands of the ``flangecal`` CLI: one module each, discovered by :mod:`flangecal.cli`.

Each module defines ``register(subparsers)``; it parses arguments, calls the library, and writes
output (JSON on stdout with ``--json``, logs on stderr). No computation lives here.
"""
