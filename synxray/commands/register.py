"""``synxray register``: fit the C-arm pose of an X-ray to a CT (2D/3D registration), write the fitted geometry."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from synxray.commands import UsageError
from synxray.commands._ct import add_input_args, load_geometry, load_input

_XRAY_SUFFIXES = (".npy", ".tif", ".tiff", ".png")


def add_parser(sub) -> None:
    c = sub.add_parser("register", help="fit the pose (primary, secondary, inplane, isocentre) of an X-ray to a CT")
    add_input_args(c)
    c.add_argument(
        "xray",
        metavar="XRAY",
        help="the X-ray on the detector of --geometry: .npy or .tif (float: the line integral, or the "
        "transmission exp(-integral) with --kind image) or an 8-bit .png (read as a linear "
        "image of the line integral; NCC ignores the scale)",
    )
    c.add_argument(
        "--geometry",
        required=True,
        metavar="G0.json",
        help="starting geometry (synxray.carm.Geometry.save): detector, SID/SDD and the initial pose",
    )
    c.add_argument("-o", "--output", required=True, metavar="G.json", help="fitted geometry (JSON)")
    c.add_argument(
        "--kind",
        default="integral",
        choices=("integral", "image"),
        help="what XRAY holds: the line integral (default) or the transmission exp(-integral)",
    )
    c.add_argument(
        "--similarity",
        default="ncc",
        choices=("ncc", "gncc", "ncc+gncc"),
        help="image similarity: normalised cross-correlation (default), gradient NCC, or their mean",
    )
    c.add_argument("--method", default="trilinear", choices=("trilinear", "siddon"), help="ray integration")
    c.add_argument(
        "--scales",
        nargs="+",
        type=int,
        default=[4, 2, 1],
        metavar="F",
        help="pyramid factors, coarse to fine (default 4 2 1)",
    )
    c.add_argument("--device", default=None, help="Warp device, e.g. cpu or cuda:0 (default: best present)")
    c.set_defaults(func=run)


def _read_xray(path: Path, kind: str) -> np.ndarray:
    suffix = path.suffix.lower()
    if suffix not in _XRAY_SUFFIXES:
        raise UsageError(f"XRAY {path} has an unknown type; pass one of {', '.join(_XRAY_SUFFIXES)}")
    if not path.is_file():
        raise UsageError(f"XRAY {path}: no such file")
    if suffix == ".npy":
        try:
            arr = np.load(path, allow_pickle=False, mmap_mode="r")  # a header claiming gigabytes maps, not allocates
        except ValueError as exc:
            raise UsageError(f"XRAY {path} is not a plain numeric .npy array ({exc})") from None
    else:
        from synxray._shared.images import read_image

        if suffix == ".png" and kind == "image":
            raise UsageError("--kind image needs float transmission values (.npy or .tif), not an 8-bit .png")
        arr = read_image(path, "XRAY")  # the header's size is checked before decoding (decompression bombs)
    if arr.ndim != 2 or not np.issubdtype(arr.dtype, np.number):
        raise UsageError(f"XRAY {path} must be a 2-D gray image, got shape {arr.shape} ({arr.dtype})")
    return arr.astype(np.float64)


#: Bytes per detector pixel of one registration step: ray origins and directions (float64), the rendered
#: integral and image, their gradients and autograd's saved samples (a bound, not a fit).
_REGISTER_BYTES_PER_PIXEL = 256
#: Bytes per voxel: the mu volume (float32), its padded copy on the device and the gradient volume.
_REGISTER_BYTES_PER_VOXEL = 16


def _check_register_memory(vol, g0) -> None:
    """Refuse, under ``$SYNXRAY_MEMORY_LIMIT``, a detector and volume whose registration would not fit."""
    from synxray._shared.memory import check_memory

    H, W = g0.detector_shape
    shape = vol.hu.shape if getattr(vol, "hu", None) is not None else vol.gray.shape
    voxels = float(shape[0]) * shape[1] * shape[2]
    check_memory(
        _REGISTER_BYTES_PER_PIXEL * float(H) * W + _REGISTER_BYTES_PER_VOXEL * voxels,
        f"registering on a detector of {H} rows x {W} columns with a {shape[0]}x{shape[1]}x{shape[2]} volume",
        "use a smaller detector_shape (bin the X-ray) or a smaller volume",
    )


def run(args) -> int:
    from synxray._shared.atomic import write_text
    from synxray.carm.registration import pose_error, register

    out = Path(args.output)
    if out.suffix.lower() != ".json":
        raise UsageError(f"--output {out} must end in .json (a synxray geometry file)")
    if out.is_dir():
        raise UsageError(f"--output {out} is an existing folder; pass a file path")
    from synxray.kernels.threads import resolve_threads

    resolve_threads(None)  # a bad $SYNXRAY_THREADS is one line naming the variable, before any work
    g0 = load_geometry(args.geometry)
    xray = _read_xray(Path(args.xray), args.kind)
    if xray.shape != g0.detector_shape:
        raise UsageError(
            f"XRAY shape {xray.shape} does not match the detector_shape {g0.detector_shape} of "
            f"{args.geometry}; set detector_shape (and pixel_pitch) to the X-ray's"
        )
    from synxray._shared.progress import Progress, stage

    stage("loading the CT")
    vol = load_input(args)
    _check_register_memory(vol, g0)  # $SYNXRAY_MEMORY_LIMIT before the first render
    # evaluations are capped at 40, 30, 20 per level (register's max_iters): the ETA is an upper bound
    with Progress(
        sum((40, 30, 20)[: len(args.scales)]) + 20 * max(0, len(args.scales) - 3), "synxray register", "evaluation"
    ) as bar:
        res = register(
            vol,
            xray,
            g0,
            kind=args.kind,
            similarity=args.similarity,
            scales=tuple(args.scales),
            method=args.method,
            device=args.device,
            callback=lambda f, it, loss, pose: (
                bar.set_postfix(f"level 1/{f}, 1 - similarity {loss:.2e}"),
                bar.update(),
            ),
        )
    write_text(out, res.geometry.to_json() + "\n")
    rot, dist = pose_error(
        g0, res.geometry, vol.hu.shape if getattr(vol, "hu", None) is not None else vol.gray.shape, vol.spacing
    )
    g = res.geometry
    print(
        f"wrote {out}: pose {g.primary:.3f} {g.secondary:.3f} {g.inplane:.3f} deg, isocentre "
        f"{' '.join(f'{v:.2f}' for v in g.isocenter)} mm (moved {rot:.2f} deg, {dist:.1f} mm from the start); "
        f"1 - {args.similarity} {res.losses[-1]:.2e}, {res.iterations} iterations, {res.seconds:.1f} s"
    )
    return 0
