"""Subcommands of the ``synxray`` command line, one module each.

Each module defines ``add_parser(subparsers)`` that adds its subparser and
sets ``func`` to its handler ``(args) -> int``.  Handlers raise
:class:`synxray.commands.UsageError` (or ``ValueError``/``TypeError``/
``OSError``) for problems the user can fix; :func:`synxray.cli.main` prints
them as one line and returns 2.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

#: Subcommand modules, in the order ``synxray --help`` lists them.
MODULES = ("demo", "dataset", "render", "sweep", "carm", "fetch_example", "sr")


class UsageError(Exception):
    """A problem the user can fix; printed as one line, exit code 2."""


def save_png_atomic(path, img8: np.ndarray) -> None:
    """Write an 8-bit image as PNG through a temporary file and a rename (no partial files)."""
    from PIL import Image

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".png.part", dir=path.parent)
    os.close(fd)
    try:
        Image.fromarray(img8).save(tmp, format="PNG")
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
