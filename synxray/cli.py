"""The ``synxray`` command line: thin over the library.

Each subcommand adds its own parser and points at one handler; errors the
user can fix end with one line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

__all__ = ["main"]


class UsageError(Exception):
    """A problem the user can fix; printed as one line, exit code 2."""


def _save_png_atomic(path: Path, img8: np.ndarray) -> None:
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".png", dir=path.parent)
    os.close(fd)
    try:
        Image.fromarray(img8).save(tmp, format="PNG")
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _cmd_demo(args) -> int:
    import synxray

    out = Path(args.output)
    if out.exists() and not out.is_dir():
        raise UsageError(f"output {out} exists and is not a folder; pass a folder path to -o")
    vol = synxray.head_phantom(args.size)
    proj = synxray.Projector(vol, device=args.device, backend=args.backend)
    angles = [(tx, ty) for ty in (-30.0, 0.0, 30.0) for tx in (-60.0, -30.0, 0.0, 30.0, 60.0)]
    views = proj.sweep(angles).cpu().numpy()
    img8 = np.clip(views, 0, 255).astype(np.uint8)
    rows, cols = 3, 5
    h, w = img8.shape[1:]
    sheet = np.zeros((rows * h, cols * w), dtype=np.uint8)
    for v, (tx, ty) in enumerate(angles):
        r, c = divmod(v, cols)
        sheet[r * h : (r + 1) * h, c * w : (c + 1) * w] = img8[v]
        _save_png_atomic(out / f"view_x{tx:+06.1f}_y{ty:+06.1f}.png", img8[v])
    _save_png_atomic(out / "contact_sheet.png", sheet)
    print(f"wrote {len(angles)} views and contact_sheet.png ({rows}x{cols}, {h}x{w} each) to {out} "
          f"[backend {proj.backend}, device {proj.device}]")
    return 0


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="synxray", description="Synthetic X-ray images from CT volumes.")
    sub = p.add_subparsers(dest="command", required=True)
    d = sub.add_parser("demo", help="render a contact sheet of the embedded head phantom")
    d.add_argument("-o", "--output", required=True, help="output folder")
    d.add_argument("--size", type=int, default=128, help="phantom size in voxels per axis (default 128)")
    d.add_argument("--device", default=None, help="Warp device, e.g. cpu or cuda:0 (default: best present)")
    d.add_argument("--backend", default="warp", help="warp or numba (default warp)")
    d.set_defaults(func=_cmd_demo)
    return p


def main(argv=None) -> int:
    """Run the command line; returns the exit code."""
    args = _parser().parse_args(argv)
    try:
        return args.func(args)
    except (UsageError, ValueError, TypeError, OSError) as exc:
        print(f"synxray {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
