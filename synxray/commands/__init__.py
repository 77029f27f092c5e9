"""Subcommands of the ``synxray`` command line, one module each.

Each module defines ``add_parser(subparsers)`` that adds its subparser and
sets ``func`` to its handler ``(args) -> int``.  Handlers raise
:class:`synxray.commands.UsageError` (or ``ValueError``/``TypeError``/
``OSError``) for problems the user can fix; :func:`synxray.cli.main` prints
them as one line and returns 2.
"""

from __future__ import annotations

import numpy as np

from synxray._shared import atomic

#: Subcommand modules, in the order ``synxray --help`` lists them.
MODULES = ("demo", "dataset", "render", "sweep", "carm", "register", "fetch_example", "sr", "serve")


class UsageError(Exception):
    """A problem the user can fix; printed as one line, exit code 2."""


def save_png_atomic(path, img8: np.ndarray) -> None:
    """Write an 8-bit image as PNG atomically (:mod:`synxray._shared.atomic`: no partial files, umask honoured)."""
    atomic.write_image(path, img8, "PNG")
