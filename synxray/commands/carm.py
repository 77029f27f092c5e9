"""``synxray carm``: one C-arm (cone-beam or parallel) view of a CT volume, with an optional needle."""

from __future__ import annotations

import numpy as np

from synxray.commands import UsageError
from synxray.commands._ct import add_input_args, load_input


def add_parser(sub) -> None:
    c = sub.add_parser("carm", help="render a C-arm (cone-beam) view from a geometry JSON, optionally with a needle")
    add_input_args(c)
    _add_output_args(c)
    _add_geometry_args(c)
    _add_model_args(c)
    _add_needle_args(c)
    _add_splat_args(c)
    _add_image_args(c)
    _add_device_args(c)
    _add_write_geometry_arg(c)
    _add_physics_args(c)
    c.set_defaults(func=run)


def _add_output_args(c) -> None:
    """Options of ``synxray carm``: the output file."""
    c.add_argument(
        "-o",
        "--output",
        required=True,
        help="output image: .png (8-bit; attenuation: the line integral scaled to its 99.5th "
        "percentile), .tif/.tiff or .npy (float32 image, or the line integral with --integral)",
    )


def _add_geometry_args(c) -> None:
    """Options of ``synxray carm``: geometry and pose."""
    c.add_argument(
        "--geometry",
        default=None,
        metavar="G.json",
        help="geometry file (synxray.carm.Geometry.save); default: cone beam, SID 750 mm, SDD 1200 mm, "
        "256x256 pixels of 1.5 mm",
    )
    c.add_argument(
        "--pose",
        nargs="+",
        type=float,
        default=None,
        metavar="DEG",
        help="override the pose: PRIMARY (LAO+/RAO-) [SECONDARY (cranial+/caudal-) [INPLANE]] degrees",
    )


def _add_model_args(c) -> None:
    """Options of ``synxray carm``: the model."""
    c.add_argument(
        "--model",
        default="lut",
        choices=("lut", "attenuation", "physics"),
        help="thesis LUT model (default), physical attenuation exp(-line integral), or physics "
        "(materials from HU, a tube spectrum, detector, optional noise/blur/scatter)",
    )


def _add_needle_args(c) -> None:
    """Options of ``synxray carm``: the needle."""
    c.add_argument(
        "--needle",
        nargs=6,
        type=float,
        default=None,
        metavar=("H0", "H1", "H2", "T0", "T1", "T2"),
        help="needle hub and tip, mm in the CT frame (along axes 0, 1, 2 from voxel [0, 0, 0])",
    )
    c.add_argument("--needle-radius", type=float, default=0.6, help="needle radius mm (default 0.6, 18 G)")
    c.add_argument("--needle-mu", type=float, default=0.23, help="needle attenuation 1/mm (default 0.23, steel)")
    c.add_argument("--needle-tip", type=float, default=2.0, help="length of the conical tip mm (default 2)")


def _add_splat_args(c) -> None:
    """Options of ``synxray carm``: how voxels reach the detector (splat, rays, air, level of detail)."""
    c.add_argument(
        "--splat",
        default=None,
        choices=("area", "nearest", "bilinear"),
        help="voxel splatting: area (default: each voxel's footprint, no grid artefacts), nearest "
        "(the thesis, with supersample 1: shows a cross and banding where a voxel is not one "
        "pixel) or bilinear",
    )
    c.add_argument(
        "--method",
        default=None,
        choices=("ray", "joseph", "splat"),
        help="renderer: joseph (attenuation's default unless --splat/--supersample is given: one ray per "
        "pixel, one bilinear sample of mu per slice), ray (one ray per pixel, trilinear mu every half voxel) "
        "or splat (voxel-driven; lut's default)",
    )
    c.add_argument(
        "--supersample", default=None, help="sub-voxels per voxel: N, or 'auto' (default 1 for nearest, auto otherwise)"
    )
    c.add_argument(
        "--air-hu",
        default="auto",
        metavar="HU",
        help="voxels below HU count as air and are skipped (faster; an approximation, see "
        "bench/RESULTS.md); 'none' keeps every voxel; default auto: -900 for the lut model "
        "(area/bilinear), none for nearest and for attenuation",
    )
    c.add_argument(
        "--body",
        action="store_true",
        help="keep only the largest connected body part above --air-hu (drops couch and padding)",
    )
    c.add_argument(
        "--lod",
        default="0",
        metavar="LEVEL",
        help="level of detail: 0 (default: the native volume) or a level 1, 2, ... of the 2x2x2-reduced "
        "volume, or auto (the coarsest level whose voxel is at most half the pixel footprint at the "
        "isocentre: faster at large pixels, up to a few %% off; bench/RESULTS.md)",
    )


def _add_image_args(c) -> None:
    """Options of ``synxray carm``: the image written (integral, look, brightness)."""
    c.add_argument("--integral", action="store_true", help="attenuation: write the line integral, not the image")
    c.add_argument("--invert", action="store_true", help="fluoroscopy look (bone dark) for .png: 255 - the 8-bit image")
    c.add_argument("--lam", type=float, default=3.6, help="brightness lambda of the lut model (default 3.6)")


def _add_device_args(c) -> None:
    """Options of ``synxray carm``: where it runs."""
    c.add_argument("--device", default=None, help="Warp device, e.g. cpu or cuda:0 (default: best present)")
    c.add_argument(
        "--backend",
        default="auto",
        choices=("auto", "warp", "numba"),
        help="default auto: Warp on CUDA, else the faster CPU backend",
    )


def _add_write_geometry_arg(c) -> None:
    """Options of ``synxray carm``: the geometry file written beside the image."""
    c.add_argument("--write-geometry", default=None, metavar="G.json", help="also save the geometry used")


def _add_physics_args(c) -> None:
    """Options of ``synxray carm``: the physics model's options, in their own help group."""
    p = c.add_argument_group("physics model (--model physics)")
    _add_beam_args(p)
    _add_detector_args(p)
    _add_look_args(p)
    _add_needle_material_arg(p)


def _add_beam_args(p) -> None:
    """Physics options of ``synxray carm``: the beam (tube spectrum or monochromatic, dose)."""
    p.add_argument(
        "--kvp",
        type=float,
        default=None,
        help="tube voltage kV of the SpekPy tungsten spectrum (default 120; needs SpekPy)",
    )
    p.add_argument(
        "--filtration",
        type=float,
        default=None,
        metavar="MM",
        help="aluminium filtration mm of the SpekPy spectrum (default 2.5)",
    )
    p.add_argument(
        "--energy",
        type=float,
        default=None,
        metavar="KEV",
        help="a monochromatic beam at KEV instead of the tube spectrum (no SpekPy needed), with the "
        "photon fluence of the default 120 kVp spectrum",
    )
    p.add_argument("--mas", type=float, default=None, help="tube current-time product mAs (default 1)")


def _add_detector_args(p) -> None:
    """Physics options of ``synxray carm``: the detector and its noise."""
    p.add_argument(
        "--detector",
        default=None,
        choices=("energy_integrating", "photon_counting"),
        help="detector signal: energy-integrating (default) or photon-counting",
    )
    p.add_argument("--noise", action="store_true", help="Poisson quantum noise at the dose given by --mas")
    p.add_argument(
        "--electronic-noise",
        type=float,
        default=None,
        metavar="PHOTONS",
        help="Gaussian electronic noise, sigma in flat-field photon equivalents (implies --noise)",
    )
    p.add_argument("--seed", type=int, default=None, help="noise seed (default 0): the same seed, the same image")


def _add_look_args(p) -> None:
    """Physics options of ``synxray carm``: the image look, blur and scatter."""
    p.add_argument(
        "--look",
        default=None,
        choices=("radiograph", "fluoroscopy", "log", "transmission"),
        help="image look: radiograph (default: -log(I/I0) windowed, bone bright), fluoroscopy "
        "(bone dark), log (the line integral), transmission (I/I0)",
    )
    p.add_argument(
        "--display-window",
        nargs=2,
        type=float,
        default=None,
        metavar=("LO", "HI"),
        help="radiograph/fluoroscopy window in line-integral units (default 0.5/99.5 percentiles)",
    )
    p.add_argument(
        "--blur", type=float, default=None, metavar="SIGMA_PX", help="detector blur: Gaussian PSF sigma in pixels"
    )
    p.add_argument(
        "--scatter",
        type=float,
        default=None,
        metavar="SPR",
        help="scatter estimate at this scatter-to-primary ratio (a convolution approximation)",
    )
    p.add_argument(
        "--scatter-sigma",
        type=float,
        default=None,
        metavar="MM",
        help="scatter kernel sigma on the detector, mm (default 40)",
    )


def _add_needle_material_arg(p) -> None:
    """Physics options of ``synxray carm``: the needle metal."""
    p.add_argument(
        "--needle-material",
        default=None,
        help="needle metal (default stainless_steel; e.g. titanium); --needle-mu is not used",
    )


#: Options of the physics model and their argparse names.
_PHYSICS_ONLY = (
    "kvp",
    "filtration",
    "energy",
    "mas",
    "detector",
    "electronic_noise",
    "seed",
    "look",
    "display_window",
    "blur",
    "scatter",
    "scatter_sigma",
    "needle_material",
)


def _physics_kwargs(args) -> dict:
    """Keyword arguments of ``render_carm(model="physics")`` from the command line (UsageError for conflicts)."""
    given = [n for n in _PHYSICS_ONLY if getattr(args, n) is not None] + (["noise"] if args.noise else [])
    if args.model != "physics":
        if given:
            flags = ", ".join("--" + n.replace("_", "-") for n in given)
            raise UsageError(f"{flags}: only for --model physics")
        return {}
    for flag in ("splat", "supersample", "method"):
        if getattr(args, flag) is not None:
            raise UsageError(f"--{flag} does not apply to --model physics (it casts rays)")
    from synxray.physics import Spectrum

    kw = {"look": args.look or "radiograph"}
    if args.energy is not None:
        if args.kvp is not None or args.filtration is not None:
            raise UsageError("--energy (a monochromatic beam) excludes --kvp and --filtration")
        from synxray.carm.physics import MONO_FLUENCE

        kw["spectrum"] = Spectrum.monochromatic(args.energy, fluence=MONO_FLUENCE)
    else:
        from synxray.carm.physics import DEFAULT_KVP, default_spectrum

        filt = None if args.filtration is None else {"Al": args.filtration}
        try:
            kw["spectrum"] = default_spectrum(DEFAULT_KVP if args.kvp is None else args.kvp, filt)
        except ImportError as exc:  # no SpekPy: one line naming the extra and --energy
            raise UsageError(f"{exc}; on the command line: --energy KEV") from None
    if args.mas is not None:
        kw["mas"] = args.mas
    if args.detector is not None:
        kw["detector"] = args.detector
    if args.electronic_noise is not None:
        kw["noise"] = {"quantum": True, "electronic": args.electronic_noise}
    elif args.noise:
        kw["noise"] = True
    if args.seed is not None:
        kw["seed"] = args.seed
    if args.display_window is not None:
        kw["window"] = tuple(args.display_window)
    if args.blur is not None:
        kw["blur"] = args.blur
    if args.scatter_sigma is not None and args.scatter is None:
        raise UsageError("--scatter-sigma needs --scatter (the scatter-to-primary ratio)")
    if args.scatter is not None:
        kw["scatter"] = (
            {"spr": args.scatter}
            if args.scatter_sigma is None
            else {"spr": args.scatter, "kernel_sigma_mm": args.scatter_sigma}
        )
    if args.needle_material is not None:
        kw["needle_material"] = args.needle_material
    return kw


def _supersample(text):
    if text is None:
        return None  # the projector's default for the splat
    if text == "auto":
        return "auto"
    try:
        return int(text)
    except ValueError:
        raise UsageError(f"--supersample must be an integer or 'auto', got {text!r}") from None


def _lod(text):
    if text == "auto":
        return text
    try:
        v = int(text)
    except ValueError:
        raise UsageError(f"--lod must be 'auto' or a level 0, 1, 2, ... (0 = native), got {text!r}") from None
    if v < 0:
        raise UsageError(f"--lod must be 'auto' or a level 0, 1, 2, ... (0 = native), got {text!r}")
    return v


def _air_hu(text):
    if text in ("auto", "none"):
        return None if text == "none" else "auto"
    try:
        return float(text)
    except ValueError:
        raise UsageError(f"--air-hu must be a number (HU), 'auto' or 'none', got {text!r}") from None


def run(args) -> int:
    from synxray._shared.images import check_output_path, save_image
    from synxray._shared.progress import stage
    from synxray.carm.needle import Needle
    from synxray.carm.projector import render_carm

    out = check_output_path(args.output)  # fail before loading anything
    if args.write_geometry:
        _check_geometry_output(args.write_geometry, out)
    if args.integral and args.model == "lut":
        raise UsageError("--integral needs --model attenuation or physics")
    stage(f"preparing the {args.model} model")  # physics: SpekPy spectrum and attenuation tables
    physics = _physics_kwargs(args)
    g = _geometry(args)
    needle = None
    if args.needle is not None:
        needle = Needle.from_points(
            args.needle, radius=args.needle_radius, mu=args.needle_mu, tip_length=args.needle_tip
        )
    sub = _supersample(args.supersample)
    air = _air_hu(args.air_hu)
    if args.model == "physics" and (args.body or air != "auto"):
        raise UsageError("--air-hu and --body do not apply to --model physics (air is a material there)")
    if args.body and air in (None, "auto") and (args.model == "attenuation" or args.splat == "nearest" or air is None):
        raise UsageError("--body needs --air-hu (the HU threshold of the body mask), e.g. --air-hu -900")
    lod = _lod(args.lod)
    stage("loading the CT")
    vol = load_input(args)
    from synxray.carm.levels import check_lod

    try:
        check_lod(lod, vol.shape)
    except ValueError as exc:
        raise UsageError(f"--lod: {exc}") from None
    stage(f"rendering (model {args.model}; the first run compiles kernels)")
    res = render_carm(
        vol,
        g,
        model=args.model,
        needle=needle,
        lam=args.lam,
        splat=args.splat,
        supersample=sub,
        device=args.device,
        backend=args.backend,
        air_hu=air,
        body=args.body,
        method=args.method,
        lod=lod,
        **physics,
    )
    img, invert = _image_to_save(res, args, out, physics)
    existed = out.exists()
    save_image(out, img, invert=invert)
    if args.write_geometry:
        _save_geometry(g, args.write_geometry, out, existed)
    _report(out, g, args.model, needle, vol, physics, res)
    return 0


def _geometry(args):
    """The ``--geometry`` file (or a 256 x 256 detector of 1.5 mm pixels), at ``--pose`` if given."""
    from synxray.carm.geometry import Geometry
    from synxray.commands._ct import load_geometry

    g = load_geometry(args.geometry) if args.geometry else Geometry(detector_shape=(256, 256), pixel_pitch=(1.5, 1.5))
    if args.pose is not None:
        if not 1 <= len(args.pose) <= 3:
            raise UsageError(f"--pose takes 1 to 3 angles (primary, secondary, inplane), got {len(args.pose)}")
        g = g.with_pose(*args.pose)
    return g


def _image_to_save(res, args, out, physics):
    """``(image, invert)`` for the output file: ``I``, the line integral, or an 8-bit look for a PNG."""
    if args.model == "physics" and not args.integral:
        img, invert = res.image, args.invert
        if out.suffix.lower() == ".png":
            img = _physics_png(res, physics["look"])
    elif args.model == "lut":
        img = res.image  # save_image clips (and inverts) I
        invert = args.invert
    elif args.integral:
        img, invert = res.integral, False
    elif out.suffix.lower() == ".png":
        # 8-bit: the negative log (line integral) scaled so its 99.5th percentile is 255 -- the
        # radiograph look, bone bright; --invert gives the fluoroscopy look, bone dark
        p = res.integral.detach().cpu().numpy()
        top = float(np.percentile(p, 99.5)) or 1.0
        img, invert = np.float32(255.0 / top) * p, args.invert
    else:
        img, invert = res.image, False
    return img, invert


def _save_geometry(g, path, out, existed) -> None:
    """Write the geometry JSON; on failure remove a new ``out`` again (both outputs or neither)."""
    try:
        g.save(path)
    except OSError as exc:  # both outputs or neither: a new image is removed again
        if not existed:
            out.unlink(missing_ok=True)
        raise UsageError(f"cannot write --write-geometry {path}: {exc.strerror or exc}; {out} was not kept") from None


def _report(out, g, model, needle, vol, physics, res) -> None:
    """The physics beam line (if any) and the ``wrote ...`` line."""
    H, W = g.detector_shape
    if physics:
        sp = physics["spectrum"]
        beam = f"{sp.kvp:g} kVp" if sp.energies_kev.size > 1 else f"{sp.kvp:g} keV"
        noise = f", noise seed {physics.get('seed', 0)}" if "noise" in physics else ""
        print(
            f"physics: {beam}, {physics.get('mas', 1.0):g} mAs, look {physics['look']}{noise}; materials "
            f"{' '.join(res.materials)}"
        )
    print(
        f"wrote {out} ({H}x{W}, {g.projection} SID {g.sid:g} SDD {g.sdd:g} mm, pose {g.primary:g} {g.secondary:g} "
        f"{g.inplane:g}, model {model}{', needle' if needle else ''}; volume {vol.shape[0]}x{vol.shape[1]}x"
        f"{vol.shape[2]}, spacing {' '.join(f'{s:g}' for s in vol.spacing)} mm)"
    )


def _check_geometry_output(path, image_out) -> None:
    """Refuse, before any work, a ``--write-geometry`` path that cannot be written."""
    import os
    from pathlib import Path

    p = Path(path)
    if p.is_dir():
        raise UsageError(f"--write-geometry {p} is an existing folder; pass a .json file path")
    if p.resolve() == Path(image_out).resolve():
        raise UsageError(f"--write-geometry {p} is the image output too; pass another path")
    parent = p.parent if str(p.parent) else Path(".")
    # missing folders are created on writing, as for -o: the nearest existing one must take them
    existing = next(q for q in (parent, *parent.parents) if q.exists())
    if not existing.is_dir():
        raise UsageError(f"--write-geometry {p}: {existing} is a file, not a folder; choose another path")
    if not os.access(existing, os.W_OK | os.X_OK) or (p.exists() and not os.access(p, os.W_OK)):
        raise UsageError(f"--write-geometry {p}: {existing} is not writable; choose a writable path")
    from synxray._shared.atomic import check_target

    check_target(p, "--write-geometry")  # a device, FIFO or link out of the folder is never replaced


def _physics_png(res, look):
    """8-bit image of a physics look: the [0, 1] looks times 255, the line integral scaled as attenuation's."""
    a = res.image.detach().cpu().numpy()
    if look in ("radiograph", "fluoroscopy", "transmission"):
        return np.float32(255.0) * np.clip(a, 0.0, 1.0)
    top = float(np.percentile(a, 99.5)) or 1.0
    return np.float32(255.0 / top) * a
