"""The ``synxray`` command line: thin over the library.

Subcommands live in :mod:`synxray.commands`, one module each.  Errors the
user can fix end with one line on stderr and exit code 2, no traceback.
Ctrl-C (SIGINT) ends with one line and exit code 130 (128 + SIGINT, the shell
convention); every writer is atomic, so only complete files remain.

Building the parser imports no torch, Warp or Numba (``synxray --help`` stays
fast): the subcommand modules import them inside their handlers.  A command
that runs longer than a couple of seconds is never silent: :func:`main` wraps
it in :func:`synxray._shared.progress.heartbeat`.
"""

from __future__ import annotations

import argparse
import difflib
import importlib
import os
import re
import sys

from synxray.commands import MODULES, UsageError

__all__ = ["main"]

#: Commands that print their own status: no heartbeat lines (serve calls progress.quiet() once it is ready).
_NO_HEARTBEAT = ("fetch-example",)


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors name the closest option to a misspelt one (``--veiw``: ``--view``).

    Python 3.14's ``suggest_on_error`` suggests close subcommand names and choices; this also
    covers option names, on every Python.  Subparsers inherit the class.
    """

    _argv: list = []

    def parse_known_args(self, args=None, namespace=None):
        self._argv = list(sys.argv[1:] if args is None else args)
        return super().parse_known_args(args, namespace)

    def error(self, message):
        super().error("; ".join([message, *_hints(message, self._actions, self._argv)]))


#: How close a misspelt name must be to a real one (difflib's ratio, compared without the
#: leading dashes, which every option shares): ``veiw``/``view`` is 0.75, the unrelated
#: ``size``/``view`` 0.5.
_CUTOFF = 0.7


def _hints(message: str, actions, argv) -> list[str]:
    """``did you mean ...?`` lines for an invalid choice (a subcommand too) and unknown ``--`` options."""
    hints = []
    bad = re.search(r"invalid choice: '([^']*)' \(choose from (.*)\)", message)
    if bad and "maybe you meant" not in message:  # Python 3.14's suggest_on_error has said it already
        choices = re.findall(r"'([^']*)'", bad.group(2))
        near = difflib.get_close_matches(bad.group(1), choices, n=1, cutoff=_CUTOFF)
        if near:
            hints.append(f"did you mean {near[0]}?")
    opts = {s[2:]: s for a in actions for s in a.option_strings if s.startswith("--")}
    for tok in argv:
        name = tok.split("=", 1)[0]
        if name.startswith("--") and name[2:] not in opts:
            near = difflib.get_close_matches(name[2:], list(opts), n=1, cutoff=_CUTOFF)
            if near:
                hints.append(f"did you mean {opts[near[0]]} (not {name})?")
    return hints


def _parser() -> argparse.ArgumentParser:
    kw = {"suggest_on_error": True} if sys.version_info >= (3, 14) else {}
    p = _Parser(prog="synxray", description="Synthetic X-ray images from CT volumes.", **kw)
    sub = p.add_subparsers(dest="command", required=True)
    for name in MODULES:
        importlib.import_module(f"synxray.commands.{name}").add_parser(sub)
    if kw:
        _each_parser(p, lambda q: setattr(q, "suggest_on_error", True))
    return p


def _each_parser(p, fn):
    fn(p)
    for a in p._actions:
        if isinstance(a, argparse._SubParsersAction):
            for q in dict.fromkeys(a.choices.values()):  # aliases map to the same parser
                _each_parser(q, fn)


def _leaf(p: argparse.ArgumentParser, args) -> argparse.ArgumentParser:
    """The (sub)subparser that ``args`` went through, e.g. ``synxray sr train``'s."""
    while True:
        subs = [a for a in p._actions if isinstance(a, argparse._SubParsersAction)]
        name = getattr(args, subs[0].dest, None) if subs else None
        if name not in (subs[0].choices if subs else {}):
            return p
        p = subs[0].choices[name]


def _namespace_clash() -> str | None:
    """A line explaining the clash when ``synxray`` was imported as a namespace package.

    Python started in the folder that *holds* the clone finds the clone folder ``synxray/``
    (which has no ``__init__.py``) before the installed package.
    """
    pkg = sys.modules.get("synxray")
    if pkg is not None and getattr(pkg, "__file__", None) is None:
        where = list(getattr(pkg, "__path__", []))
        return (
            f"Python took the folder {where[0] if where else 'synxray/'} for the synxray package (you are in the "
            "folder that holds the clone); cd into the clone or anywhere else and run again"
        )
    return None


def main(argv=None) -> int:
    """Run the command line on ``argv`` (default ``sys.argv[1:]``); returns the exit code."""
    clash = _namespace_clash()
    if clash:
        print(f"synxray: error: {clash}", file=sys.stderr)
        return 2
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        p = _parser()
        args, extras = p.parse_known_args(argv)
        if extras:  # with the usage of the subcommand they were given to, not the top level's
            leaf = _leaf(p, args)
            leaf._argv = argv
            leaf.error(f"unrecognized arguments: {' '.join(extras)}")
    except KeyboardInterrupt:  # Ctrl-C while the subcommand modules import
        print("synxray: interrupted", file=sys.stderr)
        return 130
    from synxray._shared.progress import heartbeat

    rank0 = os.environ.get("RANK", "0") == "0"  # under torchrun only rank 0 reports
    try:
        with heartbeat(f"synxray {args.command}", enabled=rank0 and args.command not in _NO_HEARTBEAT):
            return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print(f"synxray {args.command}: interrupted; complete outputs are kept, partial ones removed", file=sys.stderr)
        return 130
    except (UsageError, ValueError, TypeError, OSError) as exc:
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        print(f"synxray {args.command}: error: {msg}", file=sys.stderr)
        return 2
    except MemoryError as exc:  # an allocation the size checks did not foresee: one line, never a traceback
        print(f"synxray {args.command}: error: {_memory_error_line(exc)}", file=sys.stderr)
        return 2


def _memory_error_line(exc: MemoryError) -> str:
    """The one line for a ``MemoryError``: what failed (NumPy says how much) and the memory limit to change."""
    from synxray._shared.memory import format_bytes, memory_limit

    detail = str(exc).strip().splitlines()[0][:200] if str(exc).strip() else "an allocation failed"
    try:
        limit = f"the limit is {format_bytes(memory_limit())} (SYNXRAY_MEMORY_LIMIT, bytes; default half of memory)"
    except ValueError as bad:  # a malformed $SYNXRAY_MEMORY_LIMIT
        limit = str(bad)
    return f"out of memory ({detail}); {limit}: use a smaller input or smaller options, or free memory"


if __name__ == "__main__":
    sys.exit(main())
