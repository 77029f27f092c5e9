"""README and docs/ promise only what the repository delivers (issue 16 items 5 to 8).

Links: every relative link in README.md and docs/*.md resolves to a file of the repository,
every repository path quoted in code spans exists, and nothing points into ``shared/`` (a
clone does not have it).

Commands: the README's ``bash`` blocks are extracted and checked by these rules.

1. A block whose fence line directly follows the line ``<!-- readme-test: quick -->`` is
   *quick*: each of its commands is run, in-process through ``synxray.cli.main``, in a
   temporary folder in which ``sr/`` and ``docs/`` link to the repository's.  Quick blocks
   must stay fast (small phantoms, a few steps).  Every other README block must follow the
   line ``<!-- readme-test: not run: REASON -->`` saying why it is not run (the test suite
   itself, a server, minutes of work, the user's own data); it is only *parsed*.
2. Every ``synxray`` command in every block, quick or not, must parse with the real
   command-line parser.  Repository paths in it (``sr/configs/...``, ``docs/...``) must
   exist, and an ``sr train`` config must load and validate with its dotted overrides.
3. In quick blocks, a few kinds of command are checked without being run.  ``pip install``
   would change the environment, so it is checked to pin ``torch==2.13.0`` in the same
   command; ``python3 -m venv`` and ``. .venv/bin/activate`` make the environment the test
   already runs in (``.ci/run`` runs them for real, on a fresh clone).  ``synxray fetch-example`` downloads, so it is parsed only.  The example CT
   (``~/.cache/synxray/...``) is replaced by ``phantom:64``.
4. A run must exit 0 and leave the outputs it promises.  ``-o`` images must be readable,
   non-empty and not constant.  Dataset folders must be complete and pass
   ``synxray dataset verify``.  ``sr train`` must leave ``best.pt`` and ``last.pt``, and
   ``sr eval`` its result tables.  ``--write-geometry`` files must load with the pose that
   was asked for.
5. Read in order, every input of a command (README, then each docs page) must be a repository
   file, the phantom, the user's own data named in :data:`USER_DATA`, or an output of an
   earlier command.  The ``bash`` blocks of docs/*.md are parsed and checked this way too, never
   run.
6. The README's ``python`` blocks run, in order, in one namespace, as written.  The docs'
   ``python`` snippets are fragments and are not run: they must parse, and every synxray name
   they import or use (``from synxray import X``, ``synxray.X``) must exist.
7. Every output of a README or docs command (``-o``, ``--write-geometry``, a training run's
   folder) and ``.venv/`` are ignored by git, so the clone stays clean after the README.
"""

from __future__ import annotations

import json
import re
import shlex
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
README = ROOT / "README.md"
DOCS = sorted((ROOT / "docs").glob("*.md"))
QUICK = "<!-- readme-test: quick -->"
#: Marker of a block that is not run, followed by the reason and `` -->``.
NOT_RUN = "<!-- readme-test: not run: "
#: Stand-in for the example CT in quick commands.
PHANTOM = "phantom:64"
IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".npy")
REPO_DIRS = ("synxray", "kernels", "sr", "tests", "bench", "docs")


# ------------------------------------------------------------------ README parsing


def bash_blocks(text: str):
    """``[(quick, [command argv, ...]), ...]`` for the ```bash blocks of ``text``."""
    lines = text.splitlines()
    blocks = []
    i = 0
    while i < len(lines):
        if lines[i].strip() == "```bash":
            quick = i > 0 and lines[i - 1].strip() == QUICK
            j = i + 1
            while lines[j].strip() != "```":
                j += 1
            blocks.append((quick, commands("\n".join(lines[i + 1 : j]))))
            i = j
        i += 1
    return blocks


def block_markers(text: str):
    """The line before each ```bash fence of ``text`` (its readme-test marker, if any)."""
    lines = text.splitlines()
    return [lines[i - 1].strip() if i else "" for i, line in enumerate(lines) if line.strip() == "```bash"]


def commands(body: str):
    """Shell commands of a block body: continuations joined, comments dropped, ``&&`` split."""
    out = []
    for line in body.replace("\\\n", " ").splitlines():
        toks = shlex.split(line, comments=True)
        cur = []
        for t in toks:
            if t == "&&":
                out.append(cur)
                cur = []
            else:
                cur.append(t)
        if cur:
            out.append(cur)
    return out


def synxray_argv(cmd):
    """The ``synxray`` arguments of a command, or None when it is not a synxray command."""
    while cmd and re.fullmatch(r"[A-Z_][A-Z0-9_]*=.*", cmd[0]):  # VAR=value prefixes
        cmd = cmd[1:]
    if cmd[:2] == ["nice", "-n"]:
        cmd = cmd[3:]
    if cmd[0] == "synxray":
        return cmd[1:]
    if cmd[0] == "torchrun" and "synxray.cli" in cmd:
        return cmd[cmd.index("synxray.cli") + 1 :]
    return None


# ------------------------------------------------------------------ links

LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")
CODE = re.compile(r"`([^`\s]+)`")


def _md_files():
    return [README] + DOCS


@pytest.mark.parametrize("md", _md_files(), ids=lambda p: str(p.relative_to(ROOT)))
def test_links_resolve_inside_the_repository(md):
    text = md.read_text()
    links = LINK.findall(text)
    for target in links:
        if re.match(r"^[a-z]+:", target) or target.startswith("#"):
            continue
        path = (md.parent / target.split("#")[0]).resolve()
        assert path.is_relative_to(ROOT), f"{md.name}: link {target} leaves the repository"
        assert path.exists(), f"{md.name}: link {target} does not resolve ({path})"
    # repository paths quoted as code must exist too
    for span in CODE.findall(text):
        if span.split("/")[0] in REPO_DIRS and span.endswith((".md", ".py", ".yaml", ".json")):
            if any(c in span for c in "*?["):  # a pattern names the files it matches: at least one
                assert sorted(ROOT.glob(span)), f"{md.name}: `{span}` matches no file of the repository"
            else:
                assert (ROOT / span).exists(), f"{md.name}: `{span}` is not in the repository"
    assert not re.search(r"(?<![\w-])(\.\./)*shared/", text), f"{md.name} refers to shared/, which a clone lacks"


def test_no_file_points_outside_the_repository():
    """No source, doc or config names the session's shared folder, the seed thesis file or SPEC.md."""
    bad = re.compile(r"SPEC\.md|seed/thesis|/work/shared|\.\./shared/")
    hits = []
    files = [p for p in ROOT.iterdir() if p.is_file()]
    files += [p for d in REPO_DIRS for p in (ROOT / d).rglob("*") if p.is_file() and "__pycache__" not in p.parts]
    for p in files:
        if p.suffix in (".py", ".md", ".yaml", ".toml", ".json") and p != Path(__file__).resolve():
            if bad.search(p.read_text(errors="replace")):
                hits.append(str(p.relative_to(ROOT)))
    assert not hits, f"files refer to paths a clone lacks: {hits}"


def test_readme_links_the_docs():
    text = README.read_text()
    assert "docs/README.md" in LINK.findall(text) or "docs/" in LINK.findall(text)
    for name in ("projection.md", "orientation.md", "carm.md", "datasets.md", "sr.md"):
        assert (ROOT / "docs" / name).is_file()
        assert f"({name})" in (ROOT / "docs" / "README.md").read_text(), f"docs/README.md does not link {name}"


# ------------------------------------------------------------------ set-up


def test_two_setup_commands_and_the_torch_pin():
    text = README.read_text()
    setup = text.split("## Set up", 1)[1].split("\n## ", 1)[0]
    blocks = bash_blocks(setup)
    assert len(blocks) == 2, f"README's set-up must be two commands, found {len(blocks)} blocks"
    first, (tests,) = blocks[0][1], blocks[1][1]
    # a virtual environment first (issue 26), made and activated in the same command line
    # python3: stock Debian and Ubuntu have no `python` outside a virtual environment
    assert (
        first[0][:3] == ["python3", "-m", "venv"]
        and first[1][:1] == ["."]
        and first[1][1] == first[0][3] + "/bin/activate"
    ), first[:2]
    install = first[2]
    assert install[:2] == ["pip", "install"] and "torch==2.13.0" in install, install
    assert any(c[:2] == ["synxray", "demo"] for c in first), "the first set-up command must run the demo"
    assert tests == ["python", "-m", "pytest", "-q", "tests"]
    assert "cd " in setup, "the set-up must say to cd into the clone"
    # how a user elsewhere gets the CPU build (issue 16 item 8), and what to do without that index
    assert "https://download.pytorch.org/whl/cpu" in setup
    assert "cannot be reached, leave that option out" in setup
    # the one package stock Debian/Ubuntu lack for `python3 -m venv`
    assert "apt-get install python3-venv" in setup


def test_every_readme_block_is_run_or_says_why_not():
    text = README.read_text()
    markers = block_markers(text)
    assert len(markers) == len(bash_blocks(text))
    for n, m in enumerate(markers):
        reason = m[len(NOT_RUN) :].removesuffix("-->").strip() if m.startswith(NOT_RUN) else ""
        assert m == QUICK or (m.endswith("-->") and len(reason) > 10), (
            f"README bash block {n} follows {m!r}: mark it {QUICK} or {NOT_RUN}REASON -->"
        )


# ------------------------------------------------------------------ every command parses


def _all_commands():
    """Commands of the README's blocks and of the docs' blocks (the docs' are never run)."""
    out = []
    for md in _md_files():
        stem = "README" if md == README else md.stem
        for n, (quick, cmds) in enumerate(bash_blocks(md.read_text())):
            for cmd in cmds:
                out.append(pytest.param(quick and md == README, cmd, id=f"{stem}-block{n}-" + "-".join(cmd[:3])))
    return out


def _parse(argv):
    from synxray.cli import _parser

    try:
        return _parser().parse_args(argv)
    except SystemExit as exc:
        pytest.fail(f"README command does not parse: synxray {' '.join(argv)} (exit {exc.code})")


@pytest.mark.parametrize("quick,cmd", _all_commands())
def test_every_readme_command_parses(quick, cmd):
    if cmd[:2] == ["pip", "install"]:
        assert "torch==2.13.0" in cmd, "pin torch in the same pip command as anything depending on it"
        return
    if cmd[:3] == ["python", "-m", "pytest"]:
        return
    argv = synxray_argv(cmd)
    if argv is None:  # another program: its repository paths must exist
        for tok in cmd:
            if tok.split("/")[0] in REPO_DIRS and "/" in tok:
                assert (ROOT / tok).exists(), f"{tok} (in: {' '.join(cmd)}) is not in the repository"
        return
    args = _parse(argv)
    for tok in argv:
        if tok.split("/")[0] in ("sr", "docs") and "/" in tok:
            assert (ROOT / tok).exists(), f"{tok} (in: synxray {' '.join(argv)}) is not in the repository"
    if argv[:2] == ["sr", "train"]:
        from synxray.sr.config import load_config

        load_config(ROOT / args.config, args.overrides)  # unknown keys / bad values raise here


# ------------------------------------------------------------------ every input exists before it is read

#: The user's own data, named as placeholders in the README (CT folders, radiographs, an image).
USER_DATA = {"p1_cor/", "p2_cor/", "p2_sag/", "p3_sag/", "p4_sag/", "p5_cor/", "p5_sag/", "radiographs/", "ref.png"}


def _io(argv, args):
    """``(inputs, outputs)`` paths of one synxray command (rule: what it reads, what it writes)."""
    from synxray.sr.config import load_config

    sub = argv[0] if argv[0] not in ("dataset", "sr") else " ".join(argv[:2])
    ins, outs = [], []
    if getattr(args, "output", None):
        outs.append(args.output)
    if getattr(args, "write_geometry", None):
        outs.append(args.write_geometry)
    if sub in ("render", "sweep", "carm"):
        ins.append(args.input)
        if args.geometry:
            ins.append(args.geometry)
    elif sub == "register":
        ins += [args.input, args.xray, args.geometry]
    elif sub == "serve":
        ins.append(args.input)
    elif sub in ("dataset refsr", "dataset sisr"):
        ins += args.ct
    elif sub == "dataset xray":
        ins.append(args.images)
    elif sub == "dataset verify":
        ins.append(args.folder)
    elif sub == "fetch-example":
        outs.append(f"~/.cache/synxray/{args.name}")
    elif sub == "sr train":
        ins.append(args.config)
        cfg = load_config(ROOT / args.config, args.overrides)
        ins += [cfg["data"][f"{s}_path"] for s in ("train", "val", "test") if cfg["data"].get(f"{s}_path")]
        outs.append(cfg["train"]["out_dir"] or f"runs/{cfg['name']}")
    elif sub == "sr eval":
        ins += args.checkpoint
        if args.data != "rendered":
            ins.append(args.data)
    elif sub == "sr infer":
        ins += [p for p in (args.checkpoint, args.image, args.lr, args.ref) if p]  # no --checkpoint: the shipped model
    return ins, outs


def test_every_input_exists_before_a_command_reads_it():
    """Read in order, each command's inputs are repository files, the phantom, the user's own data
    (:data:`USER_DATA`) or the output of an earlier README command: ``--data synxray_s`` with
    nothing building ``synxray_s`` fails here."""

    def walk(md, made):
        for _, cmds in bash_blocks(md.read_text()):
            for cmd in cmds:
                argv = synxray_argv(cmd)
                if argv is None:
                    continue
                ins, outs = _io(argv, _parse(argv))
                for p in ins:
                    ok = (
                        re.fullmatch(r"phantom(:\d+)?", p)
                        or p in USER_DATA
                        or (ROOT / p).exists()
                        or any(p == m or p.startswith(m.rstrip("/") + "/") for m in made)
                    )
                    assert ok, f"{md.name}: synxray {' '.join(argv)}: nothing makes {p!r} first"
                made = made + outs
        return made

    made = walk(README, [])
    for md in DOCS:  # a docs page may use what the README made
        walk(md, made)


# ------------------------------------------------------------------ quick commands run


def _quick_commands():
    out = []
    for n, (quick, cmds) in enumerate(bash_blocks(README.read_text())):
        if quick:
            out.append(pytest.param(cmds, id=f"block{n}"))
    return out


def _substitute(argv):
    return [PHANTOM if a.startswith("~/.cache/synxray/") else a for a in argv]


def _check_image(path: Path):
    assert path.is_file() and path.stat().st_size > 0, f"{path} was not written"
    if path.suffix == ".npy":
        img = np.load(path, allow_pickle=False)
    else:
        from PIL import Image

        img = np.asarray(Image.open(path))
    assert img.ndim == 2 and img.size > 0 and np.isfinite(img).all(), (path, img.shape)
    assert img.max() > img.min(), f"{path} is constant"
    return img


def _check_outputs(argv, args, cwd: Path):
    from synxray.cli import main

    sub = argv[0] if argv[0] not in ("dataset", "sr") else " ".join(argv[:2])
    out = Path(getattr(args, "output", "") or "")
    if sub == "demo":
        sheet = _check_image(cwd / out / "contact_sheet.png")
        assert len(list((cwd / out).glob("view_*.png"))) == 15 and sheet.ndim == 2
    elif sub in ("render", "carm", "sr infer"):
        _check_image(cwd / out)
    elif sub.startswith("dataset ") and sub != "dataset verify":
        header = json.loads((cwd / out / "dataset.json").read_text())
        assert header["recipe"] == argv[1]
        assert main(["dataset", "verify", str(cwd / out)]) == 0
    elif sub == "sr train":
        over = dict(o.split("=", 1) for o in args.overrides)
        run = cwd / over.get("train.out_dir", "runs")
        assert (run / "best.pt").is_file() and (run / "last.pt").is_file()
    elif sub == "sr eval":
        import csv

        with open(cwd / out / "results.csv", newline="") as f:
            rows = list(csv.DictReader(f))
        kernels = args.kernels.split(",") if args.kernels else []
        assert rows and {"method", "kernel", "psnr", "ssim"} <= set(rows[0]), rows[:1]
        for k in kernels:
            got = [r for r in rows if r["kernel"] == k]
            assert got, f"no result row for kernel {k}"
            assert all(np.isfinite(float(r["psnr"])) and 0 < float(r["ssim"]) <= 1 for r in got), got
        assert {"Bicubic"} < {r["method"] for r in rows}, "eval must list the checkpoint beside bicubic"
        assert (cwd / out / "results.md").is_file()
    elif sub == "register":
        from synxray import Geometry

        fitted = Geometry.load(cwd / out)  # the README's target is at pose (30, 15)
        assert abs(fitted.primary - 30.0) < 1.0 and abs(fitted.secondary - 15.0) < 1.0, fitted
    write_geometry = getattr(args, "write_geometry", None)
    if write_geometry:
        from synxray import Geometry

        g = Geometry.load(cwd / write_geometry)
        if args.pose:
            assert (g.primary, g.secondary, g.inplane)[: len(args.pose)] == tuple(args.pose)


@pytest.mark.slow
@pytest.mark.parametrize("cmds", _quick_commands())
def test_quick_readme_blocks_run(cmds, tmp_path, monkeypatch):
    from synxray.cli import main

    for name in ("sr", "docs"):
        (tmp_path / name).symlink_to(ROOT / name)
    monkeypatch.chdir(tmp_path)
    for cmd in cmds:
        if cmd[:2] == ["pip", "install"]:
            assert "torch==2.13.0" in cmd
            continue
        if cmd[:3] == ["python3", "-m", "venv"] or cmd[:1] in (["."], ["source"]):
            continue  # the environment the test already runs in (.ci/run runs these for real)
        argv = synxray_argv(cmd)
        assert argv is not None, f"quick block holds a command the test cannot run: {' '.join(cmd)}"
        if argv[0] == "fetch-example":
            _parse(argv)  # network: parsed only (rule 3)
            continue
        argv = _substitute(argv)
        rc = main(argv)
        assert rc == 0, f"README command failed (exit {rc}): synxray {' '.join(argv)}"
        _check_outputs(argv, _parse(argv), tmp_path)


def test_example_geometry_file():
    """docs/example_geometry.json loads, holds what docs/carm.md says, and renders."""
    from synxray import Geometry, render_carm
    from synxray.ct.load import load_ct

    g = Geometry.load(ROOT / "docs" / "example_geometry.json")
    assert g.detector_shape == (240, 320) and g.pixel_pitch == (1.2, 1.2)
    assert (g.sid, g.sdd, g.primary, g.secondary, g.inplane) == (750.0, 1200.0, 30.0, 15.0, 0.0)
    assert g.projection == "cone" and g.isocenter is None and g.principal_point == (0.0, 0.0)
    assert g.magnification == pytest.approx(1.6)
    vol = load_ct("phantom:48")  # 1 mm voxels
    res = render_carm(vol, g, model="attenuation")
    integral = res.integral.detach().cpu().numpy()
    assert integral.shape == (240, 320) and np.isfinite(integral).all()
    # physical check of the file's magnification: at pose (0, 0) the phantom's shadow is the
    # head's width times about sdd/sid, in 1.2 mm pixels (the scalp ellipsoid spans 0.78 of the
    # half-width along axis 2, so 2 * 0.78 * 24 = 37.4 mm at the isocentre)
    flat = render_carm(vol, g.with_pose(0.0, 0.0, 0.0), model="attenuation").integral.detach().cpu().numpy()
    cols = np.flatnonzero((flat > 1e-3).any(axis=0))
    width_mm = (cols[-1] - cols[0] + 1) * 1.2
    assert 37.4 * 1.6 * 0.9 < width_mm < 37.4 * 1.6 * 1.15, width_mm


# ------------------------------------------------------------------ docs/orientation.md's claims


def _chest_ct():
    import socket

    import synxray

    try:
        return synxray.fetch_example("chest-ct-dicom")
    except OSError as exc:
        try:
            socket.create_connection(("pypi.org", 443), timeout=10).close()
        except OSError:
            pytest.skip(f"the package index is unreachable, cannot fetch the example chest CT: {exc}")
        raise


def _spine_column(img, rows):
    """Column of the brightest smoothed column mean over ``rows`` (the spine in these views)."""
    prof = img[rows].mean(axis=0)
    prof = np.convolve(prof, np.ones(9) / 9, mode="same")
    return int(np.argmax(prof[8:-8])) + 8


@pytest.mark.slow
def test_orientation_claims_on_the_chest_ct():
    """What docs/orientation.md says each view shows, checked on the real chest CT (half size)."""
    import synxray
    from synxray.ct.load import load_ct

    path = _chest_ct()
    ap_full = load_ct(path, view="ap", resample="none").gray  # 2.5 mm rows: cheaper, same anatomy
    ap = ap_full[::2, ::2, ::2]
    img = synxray.render(ap, backend="numba").numpy()
    h, w = img.shape
    # heart on the image right (the patient's left): the band beside the spine at heart level
    rows, c = slice(int(0.38 * h), int(0.55 * h)), w // 2
    left = img[rows, c - int(0.22 * w) : c - int(0.06 * w)].mean()
    right = img[rows, c + int(0.06 * w) : c + int(0.22 * w)].mean()
    assert right > left + 15, (left, right)
    # pa is ap turned 180 degrees about the head-feet axis (axes A, L reversed), so its parallel
    # mean projection is ap mirrored left-right: the heart on the image left
    pa_full = load_ct(path, view="pa", resample="none").gray
    assert np.array_equal(pa_full, ap_full[::-1, :, ::-1])
    img_pa = synxray.render(pa_full[::2, ::2, ::2], backend="numba").numpy()
    assert (
        img_pa[rows, c - int(0.22 * w) : c - int(0.06 * w)].mean()
        > img_pa[rows, c + int(0.06 * w) : c + int(0.22 * w)].mean() + 15
    )
    # tx = +30 (LAO) moves the spine right of the centre, -30 (RAO) left of it
    low = slice(int(0.64 * h), int(0.9 * h))
    lao = synxray.render(ap, angles=(30.0, 0.0), backend="numba").numpy()
    rao = synxray.render(ap, angles=(-30.0, 0.0), backend="numba").numpy()
    assert _spine_column(lao, low) > w // 2 + 5 > w // 2 - 5 > _spine_column(rao, low)
    # head up: the patient's right lung (image left) lies above the liver
    side = slice(c - int(0.3 * w), c - int(0.1 * w))
    assert img[int(0.7 * h) : int(0.85 * h), side].mean() > img[int(0.3 * h) : int(0.45 * h), side].mean() + 30
    # lateral (L, I, P) and axial (I, P, L) are proper rotations of the checked ap volume (A, I, L):
    # the lateral's columns run anterior -> posterior (face left, spine right), the axial's rows
    # anterior -> posterior (anterior up) with the patient's right on the image left
    lat = load_ct(path, view="lateral", resample="none").gray
    assert np.array_equal(lat, ap_full.transpose(2, 1, 0)[:, :, ::-1])
    axial = load_ct(path, view="axial", resample="none").gray
    assert np.array_equal(axial, ap_full.transpose(1, 0, 2)[:, ::-1, :])


# ------------------------------------------------------------------ python snippets name real API


def _python_blocks(text):
    blocks, lines, i = [], text.splitlines(), 0
    while i < len(lines):
        if lines[i].strip() == "```python":
            j = i + 1
            while lines[j].strip() != "```":
                j += 1
            blocks.append("\n".join(lines[i + 1 : j]))
            i = j
        i += 1
    return blocks


@pytest.mark.parametrize("md", _md_files(), ids=lambda p: str(p.relative_to(ROOT)))
def test_python_snippets_name_real_api(md):
    """README/docs ``python`` snippets parse, and every synxray name they import or use exists
    (they are fragments, not run: they use each other's variables and full-size volumes)."""
    import ast
    import importlib
    import importlib.util

    for src in _python_blocks(md.read_text()):
        tree = ast.parse(src)
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "synxray":
                mod = importlib.import_module(node.module)
                for alias in node.names:
                    assert hasattr(mod, alias.name) or importlib.util.find_spec(f"{node.module}.{alias.name}"), (
                        f"{md.name}: from {node.module} import {alias.name}: no such name"
                    )
            elif isinstance(node, ast.Import):
                for alias in node.names:
                    if alias.name.split(".")[0] == "synxray":
                        importlib.import_module(alias.name)
            elif isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id == "synxray":
                import synxray

                assert hasattr(synxray, node.attr), f"{md.name}: synxray.{node.attr} does not exist"


# ------------------------------------------------------------------ README python blocks run


@pytest.mark.slow
def test_readme_python_blocks_run_as_written(tmp_path, monkeypatch):
    """Every ``python`` block of README.md runs, in order, in one namespace (later blocks use
    earlier blocks' ``vol`` and ``g``), as written: a name used before it is defined, an API that
    changed or a wrong argument fails here with the block and its line."""
    import traceback

    monkeypatch.chdir(tmp_path)
    ns = {"__name__": "__readme__"}
    blocks = _python_blocks(README.read_text())
    assert blocks, "README.md has no python block"
    for n, src in enumerate(blocks):
        name = f"README.md python block {n}"
        try:
            exec(compile(src, name, "exec"), ns)
        except Exception as exc:  # noqa: BLE001  (any error of a snippet is the failure reported)
            frame = [f for f in traceback.extract_tb(exc.__traceback__) if f.filename == name]
            line = src.splitlines()[frame[-1].lineno - 1].strip() if frame else "?"
            pytest.fail(f"{name} fails at `{line}`: {type(exc).__name__}: {exc}", pytrace=False)


# ------------------------------------------------------------------ the clone stays clean


def test_every_readme_output_is_ignored_by_git():
    """``git status`` is empty after the README: ``.venv/`` and every file or folder a command of
    README.md or docs/*.md writes inside the clone are ignored (``git check-ignore``, which reads
    .gitignore)."""
    import shutil
    import subprocess

    if not (ROOT / ".git").exists() or shutil.which("git") is None:
        pytest.skip("not a git checkout")
    outs = {".venv/"}
    for md in _md_files():
        for _, cmds in bash_blocks(md.read_text()):
            for cmd in cmds:
                argv = synxray_argv(cmd)
                if argv is not None:
                    outs.update(o for o in _io(argv, _parse(argv))[1] if not o.startswith("~"))
    assert "out/demo" in outs and "out/runs/tiny" in outs, sorted(outs)  # the walk found the commands
    for o in sorted(outs):
        # a file below each output folder too: a pattern such as `out/*.png` would miss those
        for path in (o.rstrip("/"), o.rstrip("/") + "/x.png"):
            r = subprocess.run(["git", "check-ignore", "-q", "--no-index", path], cwd=ROOT, timeout=30)
            assert r.returncode == 0, f"README output {path} is not ignored by git: add it to .gitignore"
