"""Dataset recipes of the thesis (6.2, SPEC 6) as deterministic plans.

A *plan* fixes every random choice of a dataset up front from one seed: which
inputs, every reference angle, every crop box, every test group.  It is a
list of tasks, each one (CT series, block of views) or (block of radiograph
pairs), carrying the manifest records it will produce (all but the
checksums).  Workers only render, crop and write, so a plan run by one
process, a process pool or a Dask cluster gives byte-identical files.

Randomness
----------
``numpy.random.default_rng`` streams keyed by ``[seed, stream, index]``:
stream 0 selects the inputs, stream 1 draws pair ``i`` (reference angles, then
crop boxes), stream 2 draws test group ``g``.  A record's ``sample_seed`` is
its key, so any sample can be redrawn from its manifest line alone.

SynXray RefSR (``refsr``)
-------------------------
- Inputs: per CT series the 15 x 15 grid ``tx, ty in {-168, -144, ..., 168}``
  (24 degree steps, the full circle): 225 inputs.
- Reference of an input: ``(tx + u, ty + v)``, ``u, v ~ U(-45, 45)``, rounded to
  0.001 degree.
- Pairs: inputs of the training series (all but the held-out patient's) in
  the order of a seeded permutation, repeated with fresh permutations when
  more pairs are asked than inputs exist (each repeat draws new references).
  ``L`` = 1350 pairs (with the thesis's 6 training series: every input once),
  ``S`` = 410 pairs (the first 410 of the same order, so S is a subset of L).
- Crops: 5 boxes ``crop x crop`` per pair, top-left uniform over the image,
  the same box on input and reference.  Inside the body: each crop has
  ``crop_candidates`` seeded boxes (the first is the box above); the first
  whose input patch is at least ``min_body`` body is taken, else the passing
  box nearest the first one, found by exhaustive search, so a crop is below
  the threshold only when every box of its size in the view is
  (:func:`synxray.datasets.generate.choose_box`; the manifest records the box
  and its ``body_fraction``, the config the threshold).
- Splatting: ``splat="bilinear"`` by default (anti-aliased; bench/RESULTS.md
  recommends it for datasets: nearest leaves grid streaks in oblique views),
  ``"nearest"`` for the thesis-exact bins; recorded in the config.
- Model: ``model="lut"`` (default, the thesis :class:`synxray.Projector`) or
  ``"physics"`` (:class:`synxray.carm.physics.PhysicsProjector` on the fitted
  HU volume: materials, a SpekPy tube spectrum at ``kvp``, ``mas``, optional
  Poisson ``noise``), through a parallel :class:`synxray.carm.Geometry` at
  pose ``(tx, ty)`` with one pixel per voxel pitch, the Projector's rays and
  bins; recorded in the config with its options.  Noise of a view is drawn
  from ``seed = SeedSequence([seed, 3, stream, index, slot])`` (uint32), the
  sample's key with the view's slot (0 input / HR, 1 reference, ``k`` test
  reference level ``k``), recorded per file as ``noise_seeds``: it depends on
  nothing a worker does.
- Test: groups on the 20 degree grid ``{-180, -160, ..., 160}``, series taken
  in turn (so every patient, the held-out one included, appears): an HR view
  (never one of the 225 training input views)
  and 4 references at ``HR + k * 20 * (a, b)`` for levels ``k = 1..4``, with a
  direction ``(a, b) in {-1, 0, 1}^2 \\ {(0, 0)}`` drawn per group.  The
  rotation between HR and reference (the angle of ``M_ref M_HR^T``) grows
  strictly with the level.

SISR (``sisr``): the HR inputs of the RefSR pair selection (size S by
default), whole images, with LR = HR reduced x4 by a named kernel (PIL bicubic
by default); test: the HR views of the test groups.

ChestXrayRef (``xray``): a folder of radiographs, resized to ``S x S``; a
seeded permutation puts the first ``5 * G`` images into ``G`` test groups (HR +
4 references, no similarity order), the rest are training inputs, each paired
with a uniformly drawn *other* training image; 5 shared crop boxes per pair.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "SPLATS",
    "DEFAULT_SPLAT",
    "MODELS",
    "noise_seed",
    "SIZES",
    "INPUT_STEP",
    "INPUT_COUNT",
    "TEST_STEP",
    "REF_RANGE",
    "LEVELS",
    "input_grid",
    "test_grid",
    "rotation_between",
    "resolve_patients",
    "plan_refsr",
    "plan_sisr",
    "plan_xray",
    "Plan",
]

#: Pair counts of SynXray-S and SynXray-L.
SIZES = {"S": 410, "L": 1350}
INPUT_STEP = 24.0
INPUT_COUNT = 15
TEST_STEP = 20.0
REF_RANGE = 45.0
#: Similarity levels of a test group (references per group).
LEVELS = 4
N_CROPS = 5
_DIRECTIONS = [(a, b) for a in (-1, 0, 1) for b in (-1, 0, 1) if (a, b) != (0, 0)]


class Plan:
    """A planned dataset: its config, its sources and its tasks.

    Attributes
    ----------
    recipe : str
    config : dict
        Everything that determines the files (compared on resume).
    sources : list of dict
        One per CT series or radiograph.
    tasks : list of dict
        ``{"id", "series" | None, "angles" | "images", "files", "records"}``;
        ``files`` entries ``{"path", "view", "box", "lr"}`` say what to cut
        from which view and write where.
    """

    def __init__(self, recipe, config, sources, tasks):
        self.recipe, self.config, self.sources, self.tasks = recipe, config, sources, tasks

    @property
    def records(self) -> list[dict]:
        return [r for t in self.tasks for r in t["records"]]

    def counts(self) -> dict:
        recs = self.records
        split = {}
        for r in recs:
            split[r["split"]] = split.get(r["split"], 0) + 1
        return {
            "records": split,
            "files": sum(len(t["files"]) for t in self.tasks),
            "views": sum(len(t.get("angles") or t.get("images")) for t in self.tasks),
        }


def input_grid(step: float = INPUT_STEP, count: int = INPUT_COUNT) -> list[tuple[float, float]]:
    """The training input angles ``(tx, ty)``: a ``count x count`` grid centred on 0, ``tx`` major."""
    vals = [(k - (count - 1) / 2) * step for k in range(count)]
    return [(tx, ty) for tx in vals for ty in vals]


def test_grid(step: float = TEST_STEP) -> list[float]:
    """Per-axis test angles: ``-180, -180 + step, ...`` below 180."""
    n = int(round(360.0 / step))
    return [-180.0 + k * step for k in range(n)]


def rotation_between(a, b) -> float:
    """Rotation angle in degrees between the views ``a = (tx, ty)`` and ``b`` (angle of ``M_b M_a^T``)."""
    from synxray.parallel.rotation import rotation_matrix

    r = rotation_matrix(*b)[:3, :3] @ rotation_matrix(*a)[:3, :3].T
    c = (np.trace(r) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def _rng(*key) -> np.random.Generator:
    return np.random.default_rng([int(k) for k in key])


def _boxes(rng, image_size, crop, n):
    hi = image_size - crop + 1
    return [[int(rng.integers(0, hi)), int(rng.integers(0, hi)), crop, crop] for _ in range(n)]


def _check_common(image_size, crop, seed, limit, block):
    for name, v in (("image size", image_size), ("crop size", crop), ("block", block)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v <= 0:
            raise ValueError(f"{name} must be a positive integer, got {v!r}")
    if image_size % 4 or crop % 4:
        raise ValueError(f"image size and crop size must be multiples of 4 (the x4 LR), got {image_size} and {crop}")
    if image_size < 16:
        raise ValueError(f"image size must be at least 16, got {image_size}")
    if crop > image_size:
        raise ValueError(f"crop size {crop} exceeds the image size {image_size}; pass --crop-size <= --image-size")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    if limit is not None and (isinstance(limit, bool) or not isinstance(limit, (int, np.integer)) or limit <= 0):
        raise ValueError(f"limit must be a positive integer, got {limit!r}")


def _check_kernel(kernel):
    from synxray.degrade import KERNELS

    if kernel not in KERNELS:
        raise ValueError(f"unknown degradation kernel {kernel!r}; choose one of {', '.join(KERNELS)}")


def resolve_patients(cts, patients=None, reported=None) -> list[str]:
    """Patient id per CT: ``patients`` if given, else the loader's id, else ``ct<i>``."""
    if patients:
        if len(patients) != len(cts):
            raise ValueError(f"--patient gives {len(patients)} ids for {len(cts)} --ct series; give one per series")
        return [str(p) for p in patients]
    reported = reported or [None] * len(cts)
    return [str(r) if r else f"ct{i}" for i, r in enumerate(reported)]


def _pairs_wanted(size) -> int:
    if isinstance(size, str) and size.upper() in SIZES:
        return SIZES[size.upper()]
    try:
        n = int(size)
    except (TypeError, ValueError):
        raise ValueError(f"size must be S, L or a pair count, got {size!r}") from None
    if n <= 0:
        raise ValueError(f"size must be a positive pair count, got {size!r}")
    return n


def _held_out(patients, test_patient):
    uniq = list(dict.fromkeys(patients))
    if test_patient is None:
        return uniq[-1] if len(uniq) >= 2 else None
    if str(test_patient) not in uniq:
        raise ValueError(f"--test-patient {test_patient!r} is not among the patients {', '.join(uniq)}")
    if len(uniq) < 2:
        raise ValueError(f"holding out {test_patient!r} leaves no training patient; give CTs of at least 2 patients")
    return str(test_patient)


def _select_pairs(train_series, n_pairs, seed, image_size, crop, n_crops, ref_range, n_candidates=1):
    grid = input_grid()
    pool = [(s, a) for s in train_series for a in range(len(grid))]
    sel = _rng(seed, 0)
    order = []
    while len(order) < n_pairs:
        order.extend(int(i) for i in sel.permutation(len(pool)))
    pairs = []
    for i, p in enumerate(order[:n_pairs]):
        s, a = pool[p]
        rng = _rng(seed, 1, i)
        tx, ty = grid[a]
        u, v = rng.uniform(-ref_range, ref_range, size=2)
        ref = (round(tx + float(u), 3), round(ty + float(v), 3))
        boxes = _boxes(rng, image_size, crop, n_crops)
        # further candidates come after every earlier draw, so the angles and first boxes do not depend on them
        extra = _boxes(rng, image_size, crop, n_crops * (n_candidates - 1))
        cands = [[boxes[c]] + extra[c * (n_candidates - 1) : (c + 1) * (n_candidates - 1)] for c in range(n_crops)]
        pairs.append(
            {
                "pair": i,
                "series": s,
                "input_angles": [tx, ty],
                "ref_angles": list(ref),
                "boxes": boxes,
                "candidates": cands,
                "sample_seed": [seed, 1, i],
            }
        )
    return pairs


#: Splat modes a dataset may be rendered with (SPEC 5).
SPLATS = ("nearest", "bilinear")
#: Default dataset splat (bench/RESULTS.md: bilinear for datasets).
DEFAULT_SPLAT = "bilinear"


def _check_splat(splat):
    if splat not in SPLATS:
        raise ValueError(f"unknown splat mode {splat!r}; choose one of {', '.join(SPLATS)}")


#: Render models of the CT recipes: the thesis lookup table or the physics model.
MODELS = ("lut", "physics")
_NOISE_STREAM = 3


def noise_seed(key) -> int:
    """Noise seed of one physics view from its key ``[seed, 3, stream, index, slot]`` (uint32 as int)."""
    return int(np.random.SeedSequence([int(k) for k in key]).generate_state(1, np.uint32)[0])


def _check_model(model, splat, kvp, mas, noise, backend, window):
    """Validate the model options; returns ``(splat, extra config entries)``."""
    if model not in MODELS:
        raise ValueError(f"unknown model {model!r}; choose one of {', '.join(MODELS)}")
    if model == "lut":
        for name, v, default in (
            ("kvp", kvp, None),
            ("mas", mas, None),
            ("noise", noise, False),
            ("window", window, None),
        ):
            if v is not default and v != default:
                raise ValueError(f"{name} applies to model 'physics' only; pass model='physics' (--model physics)")
        splat = DEFAULT_SPLAT if splat is None else splat
        _check_splat(splat)
        return splat, {"model": "lut"}
    if splat is not None:
        raise ValueError("splat applies to model 'lut' only; drop it (--splat) for model 'physics'")
    if backend not in ("warp", None):
        raise ValueError(f"model 'physics' casts its rays with Warp; use backend 'warp', not {backend!r}")
    from synxray._shared.checks import check_number, check_window
    from synxray.carm.physics import DEFAULT_FILTRATION, DEFAULT_KVP, default_spectrum

    kvp = DEFAULT_KVP if kvp is None else kvp
    mas = 1.0 if mas is None else mas
    for name, v in (("kvp", kvp), ("mas", mas)):
        check_number(v, f"{name} must be a finite number > 0", positive=True)
    if not isinstance(noise, bool):
        raise ValueError(f"noise must be True or False, got {noise!r}")
    if window is not None:
        window = list(check_window(window, "line-integral units"))
    try:
        default_spectrum(float(kvp))  # the kVp range of SpekPy's tables is checked here, before any rendering
    except ImportError as exc:
        raise ValueError(str(exc)) from None
    phys = {
        "kvp": float(kvp),
        "mas": float(mas),
        "noise": noise,
        "spectrum": "SpekPy W anode 12 deg",
        "filtration_mm": dict(DEFAULT_FILTRATION),
        "detector": "energy_integrating",
        "geometry": "parallel, one pixel per fitted voxel pitch (mm), sdd 1200 mm for the photon count",
        "window": window if window is not None else "auto: 0.5 and 99.5 percentiles of each view",
        "noise_seed": "SeedSequence([seed, 3, stream, index, slot]) per view (recipes.noise_seed)",
    }
    return None, {
        "model": "physics",
        "physics": phys,
        "look": "fluoroscopy: 255 - rint(255 * clip((-log(I / I0) - lo) / (hi - lo), 0, 1))",
    }


def _check_body(min_body, body_level, candidates):
    if (
        isinstance(min_body, bool)
        or not isinstance(min_body, (int, float, np.integer, np.floating))
        or not (0.0 <= float(min_body) <= 1.0)
    ):
        raise ValueError(f"minimum body fraction must be in 0..1, got {min_body!r}")
    if isinstance(body_level, bool) or not isinstance(body_level, (int, np.integer)) or not 0 <= body_level < 255:
        raise ValueError(f"body level must be an integer in 0..254, got {body_level!r}")
    if isinstance(candidates, bool) or not isinstance(candidates, (int, np.integer)) or not 1 <= candidates <= 1000:
        raise ValueError(f"crop candidates must be an integer in 1..1000, got {candidates!r}")


def _test_groups(n_series, n_groups, seed):
    grid = test_grid()
    train_views = set(input_grid())
    groups = []
    for g in range(n_groups):
        rng = _rng(seed, 2, g)
        while True:  # never a training input's view (the grids meet at -120, 0, 120)
            hr = (grid[int(rng.integers(len(grid)))], grid[int(rng.integers(len(grid)))])
            if hr not in train_views:
                break
        a, b = _DIRECTIONS[int(rng.integers(len(_DIRECTIONS)))]
        refs = []
        for k in range(1, LEVELS + 1):
            ang = (hr[0] + k * TEST_STEP * a, hr[1] + k * TEST_STEP * b)
            refs.append(
                {
                    "level": k,
                    "angles": list(ang),
                    "offset_deg": k * TEST_STEP,
                    "rotation_deg": round(rotation_between(hr, ang), 6),
                }
            )
        groups.append(
            {
                "group": g,
                "series": g % n_series,
                "hr_angles": list(hr),
                "direction": [a, b],
                "refs": refs,
                "sample_seed": [seed, 2, g],
            }
        )
    return groups


def _chunks(seq, n):
    return [seq[i : i + n] for i in range(0, len(seq), n)]


def _ct_sources(cts, patients):
    return [{"ct": str(c), "patient": p, "series": s} for s, (c, p) in enumerate(zip(cts, patients))]


def _ct_config(
    recipe, cts, patients, held, seed, image_size, crop, kernel, limit, n_groups, backend, device, view, fit, extra
):
    from synxray.datasets.sources import FITS

    if fit not in FITS:
        raise ValueError(f"unknown fit {fit!r}; choose one of {', '.join(FITS)}")
    cfg = {
        "recipe": recipe,
        "cts": [str(c) for c in cts],
        "patients": list(patients),
        "held_out": held,
        "seed": int(seed),
        "image_size": int(image_size),
        "kernel": kernel,
        "limit": limit,
        "test_groups": int(n_groups),
        "backend": backend,
        "device": device,
        "view": view,
        "fit": fit,
        "input_grid": {"step": INPUT_STEP, "count": INPUT_COUNT},
        "test_step": TEST_STEP,
        "levels": LEVELS,
        "look": "fluoroscopy: 255 - rint(clip(I, 0, 255))",
    }
    if crop is not None:
        cfg["crop"] = int(crop)
    cfg.update(extra)
    return cfg


def plan_refsr(
    cts,
    *,
    patients=None,
    size="S",
    seed=0,
    image_size=512,
    crop=160,
    n_crops=N_CROPS,
    kernel="pil_bicubic",
    limit=None,
    test_groups=30,
    test_patient=None,
    ref_range=REF_RANGE,
    block=8,
    backend="warp",
    device="cpu",
    view="slice",
    fit="diagonal",
    splat=None,
    min_body=0.5,
    body_level=4,
    crop_candidates=16,
    model="lut",
    kvp=None,
    mas=None,
    noise=False,
    window=None,
) -> Plan:
    """Plan a SynXray RefSR dataset (see the module notes).

    Parameters
    ----------
    cts : list of str
        CT specs, one per series (only stored; nothing is read).
    patients : list of str
        Patient id per series (:func:`resolve_patients`).
    size : {"S", "L"} or int
        Training pairs: 410, 1350 or a count.
    seed : int
    image_size, crop : int
        View side and crop side in pixels (512 and 160 in the thesis).
    n_crops : int
        Crops per pair (5).
    kernel : str
        LR kernel recorded for on-the-fly degradation (:mod:`synxray.degrade`).
    limit : int, optional
        Build only the first ``limit`` pairs.
    test_groups : int
        Test groups (30 in the thesis); 0 for none.
    test_patient : str, optional
        Patient held out of training; default the last patient named.
    ref_range : float
        Reference angles within ``+-ref_range`` degrees per axis.
    block : int
        Pairs (or test groups) per task.
    backend, device : str
        Renderer (recorded; bytes are reproducible per backend and device).
    view : str
        CT view passed to :func:`synxray.load_ct` (recorded).
    fit : {"diagonal", "axis"}
        Volume scaling to the detector (:func:`synxray.datasets.sources.fitted_shape`).
    splat : {"bilinear", "nearest"}, optional
        Projector splat mode of ``model="lut"`` (recorded; default bilinear).
    min_body : float
        Least body fraction of a training crop's input patch, 0..1 (0: crops
        anywhere, as drawn).
    body_level : int
        A pixel is body when ``I > body_level`` (fluoroscopy value below
        ``255 - body_level``).
    crop_candidates : int
        Seeded boxes tried per crop.
    model : {"lut", "physics"}
        Render model (module notes); recorded.
    kvp : float, optional
        Tube voltage of the physics model, kV (default 120; SpekPy's range).
    mas : float, optional
        Tube current-time product per view of the physics model (default 1).
    noise : bool
        Poisson quantum noise in the physics views (seeded per view).
    window : (float, float), optional
        Display window of the physics views in line-integral units; default
        the 0.5 and 99.5 percentiles of each view.
    """
    _check_common(image_size, crop, seed, limit, block)
    _check_kernel(kernel)
    splat, model_cfg = _check_model(model, splat, kvp, mas, noise, backend, window)
    _check_body(min_body, body_level, crop_candidates)
    n_cand = int(crop_candidates) if min_body > 0 else 1
    patients = _series_patients(cts, patients)
    _check_refsr_counts(n_crops, test_groups, ref_range)
    n_pairs = _pairs_wanted(size)
    held = _held_out(patients, test_patient)
    train_series = [s for s, p in enumerate(patients) if p != held]
    pairs = _select_pairs(train_series, n_pairs, seed, image_size, crop, n_crops, float(ref_range), n_cand)
    if limit is not None:
        pairs = pairs[:limit]
    groups = _test_groups(len(cts), int(test_groups), seed)
    sources = _ct_sources(cts, patients)
    extra = {
        "size": str(size).upper() if str(size).upper() in SIZES else int(n_pairs),
        "pairs": n_pairs,
        "n_crops": int(n_crops),
        "ref_range": float(ref_range),
        "block": int(block),
        "splat": splat,
    }
    extra.update(model_cfg)
    noisy = model == "physics" and noise
    if min_body > 0:
        extra["crop_body"] = {
            "min_fraction": float(min_body),
            "level": int(body_level),
            "candidates": n_cand,
            "measured_on": "input patch",
        }
    config = _ct_config(
        "refsr",
        cts,
        patients,
        held,
        seed,
        image_size,
        crop,
        kernel,
        limit,
        test_groups,
        backend,
        device,
        view,
        fit,
        extra,
    )

    def src(s):
        return {"ct": sources[s]["ct"], "patient": sources[s]["patient"], "series": s}

    tasks = []
    for s in range(len(cts)):
        mine = [p for p in pairs if p["series"] == s]
        for chunk in _chunks(mine, block):
            tasks.append(_refsr_train_task(s, chunk, src(s), seed, kernel, crop, n_cand, noisy, model))
        tasks += _group_tasks(
            [g for g in groups if g["series"] == s],
            s,
            src(s),
            block,
            kernel,
            seed,
            image_size,
            "refsr",
            model=model,
            noisy=noisy,
        )
    return _finish("refsr", config, sources, tasks)


def _series_patients(cts, patients) -> list:
    """One patient id per CT series: ``patients`` as given, else :func:`resolve_patients`."""
    if not cts:
        raise ValueError("give at least one CT series (--ct)")
    patients = list(patients) if patients else resolve_patients(cts)
    if len(patients) != len(cts):
        raise ValueError(f"{len(patients)} patient ids for {len(cts)} CT series; give one per series")
    return patients


def _check_refsr_counts(n_crops, test_groups, ref_range) -> None:
    """Crops per pair a positive int, test groups a non-negative int, the reference range in (0, 180] degrees."""
    if isinstance(n_crops, bool) or not isinstance(n_crops, (int, np.integer)) or n_crops <= 0:
        raise ValueError(f"n_crops must be a positive integer, got {n_crops!r}")
    if not (isinstance(test_groups, (int, np.integer)) and test_groups >= 0):
        raise ValueError(f"test groups must be a non-negative integer, got {test_groups!r}")
    if not (0 < float(ref_range) <= 180):
        raise ValueError(f"ref_range must be in (0, 180] degrees, got {ref_range!r}")


def _refsr_train_task(s, chunk, source, seed, kernel, crop, n_cand, noisy, model):
    """One task of series ``s``: the input and reference view of each pair in ``chunk`` and their crops."""
    angles, files, records, seeds = [], [], [], []
    for p in chunk:
        vi, vr = len(angles), len(angles) + 1
        angles += [p["input_angles"], p["ref_angles"]]
        pseeds = [noise_seed([seed, _NOISE_STREAM, 1, p["pair"], slot]) for slot in (0, 1)]
        seeds += pseeds
        for c, box in enumerate(p["boxes"]):
            stem = f"{p['pair']:05d}_{c}"
            fi, fr = f"train/input/{stem}.png", f"train/ref/{stem}.png"
            fin = {"path": fi, "view": vi, "box": box, "lr": None}
            fre = {"path": fr, "view": vr, "box": box, "lr": None}
            if n_cand > 1:  # the worker picks the box from the rendered input view
                pick = {"candidates": p["candidates"][c], "crop_id": [p["pair"], c], "body_view": vi}
                fin.update(pick)
                fre.update(pick)
            files += [fin, fre]
            rec = {
                "split": "train",
                "recipe": "refsr",
                "pair": p["pair"],
                "crop": c,
                "source": source,
                "input_angles": p["input_angles"],
                "ref_angles": p["ref_angles"],
                "box": box,
                "kernel": kernel,
                "seed": int(seed),
                "sample_seed": p["sample_seed"],
                "files": {"input": fi, "ref": fr},
                "sizes": {"input": [crop, crop], "ref": [crop, crop]},
            }
            if noisy:
                rec["noise_seeds"] = {"input": pseeds[0], "ref": pseeds[1]}
            records.append(rec)
    return _task(s, angles, files, records, seeds, model)


def _task(s, angles, files, records, seeds, model):
    t = {"series": s, "angles": angles, "files": files, "records": records}
    if model == "physics":
        t["noise_seeds"] = seeds  # one per view
    return t


def _group_tasks(groups, s, source, block, kernel, seed, image_size, recipe, lr=False, model="lut", noisy=False):
    tasks = []
    sz = [image_size, image_size]
    for chunk in _chunks(groups, block):
        angles, files, records, seeds = [], [], [], []
        for g in chunk:
            stem = f"test/{g['group']:03d}"
            v0 = len(angles)
            gseed = [noise_seed([seed, _NOISE_STREAM, 2, g["group"], slot]) for slot in range(LEVELS + 1)]
            if recipe == "sisr":
                angles.append(g["hr_angles"])
                seeds.append(gseed[0])
                fh, fl = f"test/HR/{g['group']:03d}.png", f"test/LR/{g['group']:03d}.png"
                files += [
                    {"path": fh, "view": v0, "box": None, "lr": None},
                    {"path": fl, "view": v0, "box": None, "lr": kernel},
                ]
                rec = {
                    "split": "test",
                    "recipe": "sisr",
                    "group": g["group"],
                    "source": source,
                    "angles": g["hr_angles"],
                    "kernel": kernel,
                    "seed": int(seed),
                    "sample_seed": g["sample_seed"],
                    "files": {"HR": fh, "LR": fl},
                    "sizes": {"HR": sz, "LR": [image_size // 4, image_size // 4]},
                }
                if noisy:
                    rec["noise_seeds"] = {"HR": gseed[0], "LR": gseed[0]}
                records.append(rec)
                continue
            angles.append(g["hr_angles"])
            seeds.append(gseed[0])
            names = {"HR": f"{stem}_HR.png"}
            nseeds = {"HR": gseed[0]}
            files.append({"path": names["HR"], "view": v0, "box": None, "lr": None})
            for r in g["refs"]:
                key = f"ref_L{r['level']}"
                names[key] = f"{stem}_{key}.png"
                nseeds[key] = gseed[r["level"]]
                files.append({"path": names[key], "view": len(angles), "box": None, "lr": None})
                angles.append(r["angles"])
                seeds.append(gseed[r["level"]])
            rec = {
                "split": "test",
                "recipe": recipe,
                "group": g["group"],
                "source": source,
                "hr_angles": g["hr_angles"],
                "direction": g["direction"],
                "refs": g["refs"],
                "kernel": kernel,
                "seed": int(seed),
                "sample_seed": g["sample_seed"],
                "files": names,
                "sizes": {k: sz for k in names},
            }
            if noisy:
                rec["noise_seeds"] = nseeds
            records.append(rec)
        tasks.append(_task(s, angles, files, records, seeds, model))
    return tasks


def _finish(recipe, config, sources, tasks):
    for i, t in enumerate(tasks):
        t["id"] = f"t{i:05d}"
    return Plan(recipe, config, sources, tasks)


def plan_sisr(
    cts,
    *,
    patients=None,
    size="S",
    seed=0,
    image_size=512,
    kernel="pil_bicubic",
    limit=None,
    test_groups=30,
    test_patient=None,
    block=8,
    backend="warp",
    device="cpu",
    view="slice",
    fit="diagonal",
    splat=None,
    model="lut",
    kvp=None,
    mas=None,
    noise=False,
    window=None,
) -> Plan:
    """Plan the SISR dataset: HR inputs of the RefSR selection, LR by ``kernel`` x4 (see module notes).

    Parameters are those of :func:`plan_refsr`; the pair selection is the
    same for the same CTs, patients, size and seed.
    """
    _check_common(image_size, 4, seed, limit, block)
    _check_kernel(kernel)
    splat, model_cfg = _check_model(model, splat, kvp, mas, noise, backend, window)
    noisy = model == "physics" and noise
    patients = _series_patients(cts, patients)
    if not (isinstance(test_groups, (int, np.integer)) and test_groups >= 0):
        raise ValueError(f"test groups must be a non-negative integer, got {test_groups!r}")
    n_pairs = _pairs_wanted(size)
    held = _held_out(patients, test_patient)
    train_series = [s for s, p in enumerate(patients) if p != held]
    # same stream as refsr (crop draws use the refsr defaults, only the angles matter here)
    pairs = _select_pairs(train_series, n_pairs, seed, 512, 160, N_CROPS, REF_RANGE)
    if limit is not None:
        pairs = pairs[:limit]
    groups = _test_groups(len(cts), int(test_groups), seed)
    sources = _ct_sources(cts, patients)
    config = _ct_config(
        "sisr",
        cts,
        patients,
        held,
        seed,
        image_size,
        None,
        kernel,
        limit,
        test_groups,
        backend,
        device,
        view,
        fit,
        {
            "size": str(size).upper() if str(size).upper() in SIZES else int(n_pairs),
            "pairs": n_pairs,
            "block": int(block),
            "scale": 4,
            "splat": splat,
            **model_cfg,
        },
    )
    tasks = []
    for s in range(len(cts)):
        source = {"ct": sources[s]["ct"], "patient": sources[s]["patient"], "series": s}
        mine = [p for p in pairs if p["series"] == s]
        for chunk in _chunks(mine, block):
            tasks.append(_sisr_train_task(s, chunk, source, seed, kernel, image_size, noisy, model))
        tasks += _group_tasks(
            [g for g in groups if g["series"] == s],
            s,
            source,
            block,
            kernel,
            seed,
            image_size,
            "sisr",
            model=model,
            noisy=noisy,
        )
    return _finish("sisr", config, sources, tasks)


def _sisr_train_task(s, chunk, source, seed, kernel, image_size, noisy, model):
    """One task of series ``s``: the HR view of each pair in ``chunk``, written as HR and as LR."""
    angles, files, records, seeds = [], [], [], []
    for p in chunk:
        v = len(angles)
        angles.append(p["input_angles"])
        ns = noise_seed([seed, _NOISE_STREAM, 1, p["pair"], 0])  # the refsr input's seed
        seeds.append(ns)
        fh, fl = f"train/HR/{p['pair']:05d}.png", f"train/LR/{p['pair']:05d}.png"
        files += [
            {"path": fh, "view": v, "box": None, "lr": None},
            {"path": fl, "view": v, "box": None, "lr": kernel},
        ]
        rec = {
            "split": "train",
            "recipe": "sisr",
            "index": p["pair"],
            "source": source,
            "angles": p["input_angles"],
            "kernel": kernel,
            "seed": int(seed),
            "sample_seed": p["sample_seed"],
            "files": {"HR": fh, "LR": fl},
            "sizes": {"HR": [image_size, image_size], "LR": [image_size // 4, image_size // 4]},
        }
        if noisy:
            rec["noise_seeds"] = {"HR": ns, "LR": ns}
        records.append(rec)
    return _task(s, angles, files, records, seeds, model)


def plan_xray(
    images,
    *,
    seed=0,
    image_size=512,
    crop=160,
    n_crops=N_CROPS,
    kernel="pil_bicubic",
    limit=None,
    test_groups=None,
    block=8,
    images_dir=None,
) -> Plan:
    """Plan a ChestXrayRef dataset from radiograph names (see the module notes).

    Parameters
    ----------
    images : list of str
        Radiograph file names (relative to ``images_dir``), in a fixed order.
    test_groups : int, optional
        Groups of 1 HR + 4 references; default ``min(23, (n - 2) // 5)``.
    Other parameters as :func:`plan_refsr`.
    """
    _check_common(image_size, crop, seed, limit, block)
    _check_kernel(kernel)
    images = [str(i) for i in images]
    n = len(images)
    per = 1 + LEVELS
    if test_groups is None:
        test_groups = max(0, min(23, (n - 2) // per))
    if not (isinstance(test_groups, (int, np.integer)) and test_groups >= 0):
        raise ValueError(f"test groups must be a non-negative integer, got {test_groups!r}")
    if n - per * test_groups < 2:
        raise ValueError(
            f"{n} radiographs are too few for {test_groups} test groups of {per} plus 2 training "
            f"images; add images or lower --test-groups"
        )
    order = [int(i) for i in _rng(seed, 0).permutation(n)]
    test_imgs, train_imgs = order[: per * test_groups], order[per * test_groups :]
    config = {
        "recipe": "xray",
        "images_dir": None if images_dir is None else str(images_dir),
        "images": images,
        "seed": int(seed),
        "image_size": int(image_size),
        "crop": int(crop),
        "n_crops": int(n_crops),
        "kernel": kernel,
        "limit": limit,
        "test_groups": int(test_groups),
        "block": int(block),
        "resize": "pil_bicubic",
        "polarity": "MONOCHROME2 (MONOCHROME1 inverted)",
    }
    sources = [{"image": name} for name in images]
    pairs = []
    for i, src in enumerate(train_imgs):
        rng = _rng(seed, 1, i)
        others = [j for j in train_imgs if j != src]
        ref = others[int(rng.integers(len(others)))]
        pairs.append(
            {
                "pair": i,
                "input": src,
                "ref": ref,
                "boxes": _boxes(rng, image_size, crop, n_crops),
                "sample_seed": [seed, 1, i],
            }
        )
    if limit is not None:
        pairs = pairs[:limit]
    tasks = [_xray_train_task(chunk, images, kernel, seed, crop) for chunk in _chunks(pairs, block)]
    for chunk in _chunks(list(range(test_groups)), block):
        tasks.append(
            _xray_test_task(
                chunk, [test_imgs[g * per : (g + 1) * per] for g in chunk], images, kernel, seed, image_size
            )
        )
    return _finish("xray", config, sources, tasks)


def _xray_train_task(chunk, images, kernel, seed, crop):
    """One task: the input and reference radiograph of each pair in ``chunk`` and their crops."""
    views, files, records = [], [], []
    for p in chunk:
        vi, vr = len(views), len(views) + 1
        views += [images[p["input"]], images[p["ref"]]]
        for c, box in enumerate(p["boxes"]):
            stem = f"{p['pair']:05d}_{c}"
            fi, fr = f"train/input/{stem}.png", f"train/ref/{stem}.png"
            files += [
                {"path": fi, "view": vi, "box": box, "lr": None},
                {"path": fr, "view": vr, "box": box, "lr": None},
            ]
            records.append(
                {
                    "split": "train",
                    "recipe": "xray",
                    "pair": p["pair"],
                    "crop": c,
                    "source": {"input": images[p["input"]], "ref": images[p["ref"]]},
                    "box": box,
                    "kernel": kernel,
                    "seed": int(seed),
                    "sample_seed": p["sample_seed"],
                    "files": {"input": fi, "ref": fr},
                    "sizes": {"input": [crop, crop], "ref": [crop, crop]},
                }
            )
    return {"series": None, "images": views, "files": files, "records": records}


def _xray_test_task(chunk, group_members, images, kernel, seed, image_size):
    """One task: each test group ``g`` of ``chunk``, its radiographs ``group_members`` (HR first, then the references)."""
    sz = [image_size, image_size]
    views, files, records = [], [], []
    for g, members in zip(chunk, group_members):
        stem = f"test/{g:03d}"
        names = {"HR": f"{stem}_HR.png"}
        files.append({"path": names["HR"], "view": len(views), "box": None, "lr": None})
        views.append(images[members[0]])
        for k, m in enumerate(members[1:], 1):
            names[f"ref_{k}"] = f"{stem}_ref_{k}.png"
            files.append({"path": names[f"ref_{k}"], "view": len(views), "box": None, "lr": None})
            views.append(images[m])
        records.append(
            {
                "split": "test",
                "recipe": "xray",
                "group": g,
                "source": {"HR": images[members[0]], "refs": [images[m] for m in members[1:]]},
                "kernel": kernel,
                "seed": int(seed),
                "sample_seed": [seed, 2, g],
                "files": names,
                "sizes": {k: sz for k in names},
            }
        )
    return {"series": None, "images": views, "files": files, "records": records}
