"""The ``synxray`` command line: thin over the library.

Subcommands live in :mod:`synxray.commands`, one module each.  Errors the
user can fix end with one line on stderr and exit code 2, no traceback.
Ctrl-C (SIGINT) ends with one line and exit code 130 (128 + SIGINT, the shell
convention); every writer is atomic, so only complete files remain.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from synxray.commands import MODULES, UsageError

__all__ = ["main"]


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="synxray", description="Synthetic X-ray images from CT volumes.")
    sub = p.add_subparsers(dest="command", required=True)
    for name in MODULES:
        importlib.import_module(f"synxray.commands.{name}").add_parser(sub)
    return p


def main(argv=None) -> int:
    """Run the command line on ``argv`` (default ``sys.argv[1:]``); returns the exit code."""
    try:
        args = _parser().parse_args(argv)
    except KeyboardInterrupt:  # Ctrl-C while the subcommand modules import
        print("synxray: interrupted", file=sys.stderr)
        return 130
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print(f"synxray {args.command}: interrupted; complete outputs are kept, partial ones removed",
              file=sys.stderr)
        return 130
    except (UsageError, ValueError, TypeError, OSError) as exc:
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        print(f"synxray {args.command}: error: {msg}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
