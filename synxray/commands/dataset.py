"""``synxray dataset``: build SynXray RefSR / SISR / ChestXrayRef datasets, verify them.

Examples::

    synxray dataset refsr --ct p1_cor/ p2_cor/ p2_sag/ --patient 1 2 2 --size S -o synxray_s
    synxray dataset refsr --ct phantom:96 phantom:96 --patient a b --image-size 128 --crop-size 32 --limit 4 -o trial
    synxray dataset sisr --ct p1_cor/ p2_cor/ --patient 1 2 -o synxray_sisr
    synxray dataset refsr --ct phantom:64 --image-size 64 --crop-size 32 --limit 2 --model physics --kvp 100 \
        --mas 1 --noise -o trial_physics
    synxray dataset xray --images radiographs/ -o chestxrayref
    synxray dataset verify synxray_s

A killed build resumes when rerun with the same arguments; ``--scheduler
tcp://host:8786`` runs the tasks on a Dask cluster that sees the output folder.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

from synxray.commands import UsageError


def _common(p, *, crop=True, test_groups=30):
    p.add_argument("-o", "--output", required=True, help="output folder (new, empty, or a build to resume)")
    p.add_argument("--seed", type=int, default=0, help="seed of every random choice (default 0)")
    p.add_argument(
        "--limit",
        type=int,
        default=None,
        help="quick trial: build only the first N training pairs and at most N test groups "
        "(unless --test-groups is given)",
    )
    p.add_argument("--image-size", type=int, default=512, help="view side in pixels (default 512)")
    if crop:
        p.add_argument("--crop-size", type=int, default=160, help="crop side in pixels (default 160)")
    p.add_argument(
        "--kernel",
        default="pil_bicubic",
        help="LR degradation kernel recorded / applied (synxray.degrade; default pil_bicubic)",
    )
    if test_groups is None:
        p.add_argument(
            "--test-groups",
            type=int,
            default=None,
            help="test groups of 1 HR + 4 references (default min(23, (images - 2) // 5))",
        )
    else:
        p.add_argument(
            "--test-groups",
            type=int,
            default=None,
            help=f"test groups of 1 HR + 4 references (default {test_groups}, or N with --limit N)",
        )
        p.set_defaults(default_test_groups=test_groups)
    p.add_argument(
        "--workers", type=int, default=os.cpu_count() or 1, help="local worker processes (default: the CPU count)"
    )
    p.add_argument("--scheduler", default=None, help="Dask scheduler address, e.g. tcp://host:8786")
    p.add_argument(
        "--scheduler-timeout", type=float, default=20.0, help="seconds to wait for the Dask scheduler (default 20)"
    )
    p.add_argument("--block", type=int, default=8, help="pairs (or test groups) per task (default 8)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _ct_args(p):
    p.add_argument(
        "--ct",
        nargs="+",
        required=True,
        metavar="PATH",
        help="CT series: DICOM folder / NIfTI (synxray.load_ct), .npy uint8 volume, or phantom:N",
    )
    p.add_argument(
        "--patient",
        nargs="+",
        default=None,
        metavar="ID",
        help="patient id per --ct series (default: the loader's PatientID, else ct0, ct1, ...)",
    )
    p.add_argument(
        "--test-patient", default=None, help="patient held out of training (default: the last patient named)"
    )
    p.add_argument("--size", default=None, help="S (410 pairs), L (1350 pairs) or a pair count")
    p.add_argument(
        "--view",
        default="slice",
        help="CT view at angles (0, 0), passed to synxray.load_ct: slice, ap, pa, lateral, axial",
    )
    p.add_argument(
        "--fit",
        default="diagonal",
        choices=("diagonal", "axis"),
        help="scale the CT so its box diagonal spans the view (no view cropped; default) or its "
        "longest axis (fills the frame like the thesis's 512x512 slices; oblique views lose corners)",
    )
    p.add_argument("--backend", default="warp", help="renderer: warp or numba (default warp)")
    p.add_argument(
        "--splat",
        default=None,
        choices=("bilinear", "nearest"),
        help="projector splat of --model lut: bilinear (anti-aliased, default) or nearest (thesis-exact "
        "bins, grid streaks in oblique views)",
    )
    p.add_argument(
        "--model",
        default="lut",
        choices=("lut", "physics"),
        help="render model: lut (the thesis projector, default) or physics (materials from HU, a SpekPy "
        "tube spectrum, optional quantum noise; Warp rays)",
    )
    p.add_argument("--kvp", type=float, default=None, help="--model physics: tube voltage in kV (default 120)")
    p.add_argument(
        "--mas", type=float, default=None, help="--model physics: tube current-time product per view in mAs (default 1)"
    )
    p.add_argument(
        "--noise",
        action="store_true",
        help="--model physics: Poisson quantum noise, seeded per view from --seed (recorded)",
    )
    p.add_argument(
        "--display-window",
        type=float,
        nargs=2,
        default=None,
        metavar=("LO", "HI"),
        help="--model physics: window of -log(I/I0) (default: 0.5 and 99.5 percentiles of each view)",
    )
    p.add_argument(
        "--device",
        default=None,
        help="Warp device, e.g. cpu or cuda:0 (default: best present, as in render; recorded in the "
        "manifest; rebuilds are byte-identical on the Warp CPU backend)",
    )


def add_parser(sub) -> None:
    d = sub.add_parser("dataset", help="build SynXray RefSR, SISR and ChestXrayRef datasets; verify them")
    kinds = d.add_subparsers(dest="kind", required=True)
    r = kinds.add_parser("refsr", help="SynXray RefSR from CT series (thesis 6.2.1)")
    _ct_args(r)
    _common(r)
    r.add_argument(
        "--min-body",
        type=float,
        default=0.5,
        metavar="F",
        help="least body fraction of a training crop (input patch, pixels with I > 4); boxes below "
        "are redrawn, up to 16 seeded tries per crop (default 0.5; 0: crops anywhere)",
    )
    r.set_defaults(func=run, default_size="S")
    s = kinds.add_parser("sisr", help="SISR pairs: HR inputs of the RefSR selection, LR x4 (thesis 6.2.3)")
    _ct_args(s)
    _common(s, crop=False)
    s.set_defaults(func=run, default_size="S")
    x = kinds.add_parser("xray", help="ChestXrayRef from a folder of radiographs, DICOM or PNG (thesis 6.2.2)")
    x.add_argument("--images", required=True, help="folder of radiographs (.dcm, .png, .jpg, .tif)")
    _common(x, test_groups=None)
    x.set_defaults(func=run)
    from synxray.commands import dataset_carm

    dataset_carm.add_parser(kinds)
    v = kinds.add_parser("verify", help="check a dataset folder against its manifest")
    v.add_argument("folder", help="dataset folder")
    v.set_defaults(func=run)


def _log(msg: str) -> None:
    print(msg, file=sys.stderr)


def _test_groups(args) -> None:
    """Resolve --test-groups: --limit N caps the default too, and says so."""
    if args.test_groups is not None or getattr(args, "default_test_groups", None) is None:
        return
    args.test_groups = args.default_test_groups
    if args.limit is not None and args.limit < args.test_groups:
        args.test_groups = args.limit
        _log(
            f"--limit {args.limit}: at most {args.limit} training pairs and {args.limit} of "
            f"{args.default_test_groups} test groups (pass --test-groups to choose)"
        )


def _check_args(args) -> None:
    if args.workers < 1:
        raise UsageError(f"--workers must be at least 1, got {args.workers}")
    _test_groups(args)
    if args.kind in ("refsr", "sisr"):
        from synxray._shared.devices import resolve

        if args.model == "physics" and args.backend != "warp":
            raise UsageError(f"--model physics casts its rays with Warp; use --backend warp, not {args.backend!r}")
        args.backend, args.device = resolve(args.backend, args.device)


def _plan_ct(args, patients, test_patient=True):
    from synxray.datasets import plan_refsr, plan_sisr

    common = dict(
        patients=patients,
        size=args.size or args.default_size,
        seed=args.seed,
        image_size=args.image_size,
        kernel=args.kernel,
        limit=args.limit,
        test_groups=args.test_groups,
        test_patient=args.test_patient if test_patient else None,
        block=args.block,
        backend=args.backend,
        device=args.device,
        view=args.view,
        fit=args.fit,
        splat=args.splat,
        model=args.model,
        kvp=args.kvp,
        mas=args.mas,
        noise=args.noise,
        window=args.display_window,
    )
    if args.kind == "refsr":
        return plan_refsr(args.ct, crop=args.crop_size, min_body=args.min_body, **common)
    return plan_sisr(args.ct, **common)


def _report(kind, out, plan, summary) -> None:
    c = plan.counts()
    recs = ", ".join(f"{k} {v}" for k, v in sorted(c["records"].items()))
    if summary["state"] == "complete":
        print(f"{out}: {kind} dataset already complete ({recs}); nothing to do")
        return
    verb = "resumed and finished" if summary["state"] == "resumed" else "built"
    print(
        f"{verb} {kind} dataset in {out}: records {recs}; {c['files']} files; "
        f"{summary['views']} images rendered/read in {summary['seconds']:.1f} s "
        f"({summary['images_per_s']:.2f} images/s)"
    )


def run(args) -> int:
    from synxray.datasets import check_output

    if args.kind == "verify":
        return _verify(args.folder)
    _check_args(args)
    out = Path(args.output)
    state = check_output(out)
    progress = not args.quiet
    opts = dict(
        workers=args.workers,
        scheduler=args.scheduler,
        scheduler_timeout=args.scheduler_timeout,
        progress=progress,
        log=_log,
    )
    if args.kind == "xray":
        return _run_xray(args, out, opts)
    return _run_ct(args, out, state, opts)


def _run_xray(args, out: Path, opts: dict) -> int:
    """``synxray dataset xray``: plan the radiograph pairs and build them."""
    from synxray.datasets import build, plan_xray
    from synxray.datasets.sources import list_radiographs

    names = [p.name for p in list_radiographs(args.images)]
    if len(names) < 2:
        raise UsageError(f"--images {args.images!r} holds {len(names)} radiographs; at least 2 are needed")
    auto = max(0, min(23, (len(names) - 2) // 5))
    if args.test_groups is None and args.limit is not None and args.limit < auto:
        args.test_groups = args.limit
        _log(
            f"--limit {args.limit}: at most {args.limit} training pairs and {args.limit} of {auto} test "
            "groups (pass --test-groups to choose)"
        )
    plan = plan_xray(
        names,
        seed=args.seed,
        image_size=args.image_size,
        crop=args.crop_size,
        kernel=args.kernel,
        limit=args.limit,
        test_groups=args.test_groups,
        block=args.block,
        images_dir=args.images,
    )
    summary = build(plan, out, images_dir=args.images, **opts)
    _report("xray", out, plan, summary)
    return 0


def _run_ct(args, out: Path, state: str, opts: dict) -> int:
    """``synxray dataset refsr|sisr``: report a finished build, or check every option, read the CTs and build."""
    from synxray.datasets import build, prepare_volumes, read_header, resolve_patients

    progress = opts["progress"]
    if state == "complete":
        cfg = read_header(out).get("config", {})
        if cfg.get("recipe") != args.kind or cfg.get("cts") != [str(c) for c in args.ct]:
            raise UsageError(f"{out} holds a finished dataset built with other settings; use a new folder")
        plan = _plan_ct(args, args.patient or cfg["patients"])
        summary = build(plan, out, **opts)
        _report(args.kind, out, plan, summary)
        return 0
    if args.patient and len(args.patient) != len(args.ct):
        raise UsageError(f"--patient gives {len(args.patient)} ids for {len(args.ct)} --ct series; give one per series")
    from synxray.datasets.sources import parse_ct_spec

    for spec in args.ct:
        if parse_ct_spec(spec)["kind"] != "ct" and args.view != "slice":
            raise UsageError(
                f"--ct {spec!r}: --view {args.view} needs a CT file read by synxray.load_ct; "
                "phantom and .npy volumes are used as stored"
            )
    # check every option before the (slow) CT loading; patient ids may still come from the files
    _plan_ct(args, args.patient or resolve_patients(args.ct), test_patient=bool(args.patient))
    from synxray.datasets.generate import discard_empty_work
    from synxray.datasets.lock import BuildLock

    created = not out.exists()
    try:
        with BuildLock(out / ".work" / "lock", log=_log):  # held from the first file written to the last
            volumes = prepare_volumes(
                args.ct,
                out / ".work",
                args.image_size,
                log=_log if progress else None,
                view=args.view,
                fit=args.fit,
                model=args.model,
            )
            patients = resolve_patients(args.ct, args.patient, [v["patient"] for v in volumes])
            plan = _plan_ct(args, patients)
            if plan.config["held_out"] is None:
                _log(f"note: one patient only ({patients[0]}); no patient is held out of training")
            summary = build(plan, out, volumes=volumes, lock_held=True, **opts)
    except BaseException:
        discard_empty_work(out, created)  # a failure before any work leaves no empty .work folder
        raise
    _report(args.kind, out, plan, summary)
    return 0


def _verify(folder) -> int:
    from synxray.datasets import read_header, read_manifest, verify_dataset

    problems = verify_dataset(folder)
    if problems:
        for line in problems[:20]:
            print(f"{folder}: {line}", file=sys.stderr)
        more = " (first 20 shown)" if len(problems) > 20 else ""
        print(f"{folder}: FAILED, {len(problems)} problems{more}", file=sys.stderr)
        return 1
    header = read_header(folder)
    records = read_manifest(folder)
    n_files = sum(len(r["files"]) for r in records)
    print(f"{folder}: ok, {header['recipe']} dataset, {len(records)} records, {n_files} files match the manifest")
    return 0
