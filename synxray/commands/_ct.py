"""Options shared by ``synxray render`` and ``synxray sweep``: the CT input and the projector."""

from __future__ import annotations

from synxray.commands import UsageError


def add_input_args(p) -> None:
    """CT input, view and resampling options."""
    p.add_argument(
        "input",
        metavar="INPUT",
        help="DICOM series folder, .nii/.nii.gz or .npy file, folder of 8-bit PNG/TIFF slices, "
        "or 'phantom[:SIZE]' for the embedded head phantom (SIZE voxels of 1 mm per axis, default 256)",
    )
    p.add_argument(
        "--view",
        default="slice",
        choices=("slice", "ap", "pa", "lateral", "axial"),
        help="patient view at angles (0, 0) (default slice: rays along the file's slice axis)",
    )
    p.add_argument(
        "--window",
        nargs=2,
        type=float,
        metavar=("LO", "HI"),
        default=(-1000.0, 1000.0),
        help="HU mapped to gray 0 and 255 (default -1000 1000)",
    )
    p.add_argument("--series", default=None, metavar="UID", help="SeriesInstanceUID when a folder holds several")
    p.add_argument(
        "--resample",
        default="isotropic",
        choices=("isotropic", "none"),
        help="slice interpolation to isotropic voxels (default) or none",
    )
    p.add_argument(
        "--insert",
        type=int,
        default=None,
        metavar="K",
        help="insert K interpolated slices between neighbours instead (thesis interpolation number)",
    )
    p.add_argument(
        "--spacing",
        nargs=3,
        type=float,
        default=None,
        metavar=("DZ", "DY", "DX"),
        help="voxel spacing in mm (slice, row, column) for .npy/PNG input or to override the header",
    )


def add_projector_args(p, splat="nearest") -> None:
    """Projector options; ``splat`` is the default voxel splat (``sweep`` passes bilinear: no dot holes)."""
    p.add_argument("--lam", type=float, default=3.6, help="brightness lambda (default 3.6; thesis 2.5 to 4.5)")
    p.add_argument("--invert", action="store_true", help="fluoroscopy look 255 - clip(I, 0, 255), bone dark")
    p.add_argument("--device", default=None, help="Warp device, e.g. cpu or cuda:0 (default: best present)")
    p.add_argument(
        "--backend",
        default="auto",
        choices=("auto", "warp", "numba"),
        help="default auto: Warp on CUDA, else the faster CPU backend",
    )
    p.add_argument(
        "--detector",
        nargs=2,
        type=int,
        default=None,
        metavar=("H", "W"),
        help="detector bins (default: the volume's rows x columns)",
    )
    p.add_argument(
        "--splat",
        default=splat,
        choices=("nearest", "bilinear", "area"),
        help=f"nearest (the thesis; dot holes near tx = +-90), bilinear (anti-aliased) or, with --geometry, "
        f"area (default {splat})",
    )
    p.add_argument("--supersample", type=int, default=1, metavar="S", help="S^3 sub-voxels per voxel (default 1)")
    p.add_argument(
        "--accumulate",
        default="float32",
        choices=("float32", "float64", "fixed"),
        help="float32 (default), float64 or fixed (exact int64)",
    )
    p.add_argument(
        "--air-threshold",
        type=int,
        default=None,
        metavar="G",
        help="give gray values below G no weight (an approximation; default off)",
    )
    p.add_argument(
        "--geometry",
        default=None,
        metavar="G.json",
        help="C-arm geometry file (synxray.carm.Geometry.save): render through it with the thesis "
        "LUT, the angles becoming its pose (primary, secondary); see also 'synxray carm'",
    )


def load_input(args):
    """The :class:`synxray.Volume` named by ``args.input`` and the input options."""
    from synxray.ct.load import load_ct

    return load_ct(
        args.input,
        window=tuple(args.window),
        resample=args.resample,
        insert=args.insert,
        view=args.view,
        series=args.series,
        spacing=args.spacing,
    )


def load_geometry(path):
    """:meth:`synxray.carm.Geometry.load` with one-line messages for a missing or unreadable file."""
    import sys

    from synxray.carm.geometry import Geometry

    try:  # a hand-written file may leave fields out: say which defaults it took
        return Geometry.load(path, report=lambda line: print(f"synxray: note: {line}", file=sys.stderr))
    except FileNotFoundError:
        raise UsageError(
            f"--geometry {path}: no such file; write one with 'synxray carm --write-geometry' "
            "or synxray.carm.Geometry.save"
        ) from None
    except IsADirectoryError:
        raise UsageError(f"--geometry {path} is a folder; pass a geometry .json file") from None
    except OSError as exc:
        raise UsageError(
            f"--geometry {path}: cannot read it ({exc.strerror or exc}); check the path and its permissions"
        ) from None


class _CarmViews:
    """A :class:`synxray.CarmProjector` (lut model) behind the ``render``/``sweep`` interface of a Projector."""

    def __init__(self, vol, args):
        from synxray.carm.projector import CarmProjector

        if args.detector is not None:
            raise UsageError("--detector and --geometry both set the detector; give the size in the geometry file")
        self.geometry = load_geometry(args.geometry)
        self._proj = CarmProjector(
            vol,
            model="lut",
            lam=args.lam,
            device=args.device,
            backend=args.backend,
            splat=args.splat,
            supersample=args.supersample,
        )
        self.backend, self.device = self._proj.backend, self._proj.device
        self.detector_shape = tuple(self.geometry.detector_shape)

    def render(self, angles):
        return self._proj.render(self.geometry.with_pose(*angles)).image

    def render_pose(self):
        """The view at the pose saved in the geometry file."""
        return self._proj.render(self.geometry).image

    def sweep(self, angles):
        return self._proj.sweep([self.geometry.with_pose(*a) for a in angles]).image


def make_projector(vol, args):
    """A :class:`synxray.Projector` with the projector options of ``args`` (or C-arm views with ``--geometry``)."""
    from synxray.parallel.projector import Projector

    if getattr(args, "geometry", None):
        if args.accumulate != "float32" or args.air_threshold is not None:
            raise UsageError(
                "--geometry renders take --splat and --supersample only; drop --accumulate/--air-threshold"
            )
        return _CarmViews(vol, args)
    detector = tuple(args.detector) if args.detector is not None else None
    return Projector(
        vol,
        lam=args.lam,
        device=args.device,
        backend=args.backend,
        detector_shape=detector,
        splat=args.splat,
        supersample=args.supersample,
        accumulate=args.accumulate,
        air_threshold=args.air_threshold,
    )
