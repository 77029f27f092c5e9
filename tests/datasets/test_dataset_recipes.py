"""Dataset recipes as plans (no rendering): counts, angles, crops, groups, split, validation.

Expected values come from the thesis (6.2, SPEC 6) and from independent
numpy geometry written here, not from the recipe module.
"""

import math
from collections import Counter

import numpy as np
import pytest

from synxray.datasets import plan_refsr, plan_sisr, plan_xray
from synxray.datasets.recipes import input_grid

# Table 5 of the thesis: 7 series of 5 patients; patient 4 is held out of training
THESIS_CTS = ["p1_cor", "p2_cor", "p2_sag", "p3_sag", "p4_sag", "p5_cor", "p5_sag"]
THESIS_PATIENTS = ["1", "2", "2", "3", "4", "5", "5"]


def _rx(t):
    c, s = math.cos(math.radians(t)), math.sin(math.radians(t))
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(t):
    c, s = math.cos(math.radians(t)), math.sin(math.radians(t))
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rot_deg(a, b):
    """Rotation angle between views a and b, from SPEC 2's M = Rx(tx) Ry(ty)."""
    ma, mb = _rx(a[0]) @ _ry(a[1]), _rx(b[0]) @ _ry(b[1])
    return math.degrees(math.acos(np.clip((np.trace(mb @ ma.T) - 1) / 2, -1, 1)))


def _train(plan):
    return [r for r in plan.records if r["split"] == "train"]


def _pairs(plan):
    out = {}
    for r in _train(plan):
        out.setdefault(r.get("pair", r.get("index")), []).append(r)
    return out


@pytest.fixture(scope="module")
def thesis_L():
    return plan_refsr(THESIS_CTS, patients=THESIS_PATIENTS, size="L", seed=3, test_patient="4")


@pytest.fixture(scope="module")
def thesis_S():
    return plan_refsr(THESIS_CTS, patients=THESIS_PATIENTS, size="S", seed=3, test_patient="4")


def test_input_grid_is_15x15_at_24_degrees():
    grid = input_grid()
    assert len(grid) == 225 and len(set(grid)) == 225
    vals = sorted({a for a, _ in grid})
    assert vals == [-168.0 + 24.0 * k for k in range(15)]
    assert sorted({b for _, b in grid}) == vals


def test_L_uses_all_225_inputs_of_each_training_series(thesis_L):
    pairs = _pairs(thesis_L)
    assert len(pairs) == 1350
    per_series = Counter(recs[0]["source"]["series"] for recs in pairs.values())
    # six training series (patient 4's one series held out), 225 inputs each
    assert per_series == {s: 225 for s in (0, 1, 2, 3, 5, 6)}
    for s in per_series:
        angles = {tuple(recs[0]["input_angles"]) for recs in pairs.values() if recs[0]["source"]["series"] == s}
        assert angles == set(input_grid())


def test_S_is_410_distinct_pairs_and_a_subset_of_L(thesis_S, thesis_L):
    s, big = _pairs(thesis_S), _pairs(thesis_L)
    assert len(s) == 410
    keys = {(r[0]["source"]["series"], tuple(r[0]["input_angles"])) for r in s.values()}
    assert len(keys) == 410
    assert all(s[i][0]["ref_angles"] == big[i][0]["ref_angles"] for i in s)
    assert len(_train(thesis_S)) == 2050 and len(_train(thesis_L)) == 6750  # the thesis's patch counts


def test_five_crops_per_pair_same_box_inside_image(thesis_S):
    for recs in _pairs(thesis_S).values():
        assert sorted(r["crop"] for r in recs) == [0, 1, 2, 3, 4]
        for r in recs:
            top, left, h, w = r["box"]
            assert (h, w) == (160, 160) and 0 <= top <= 512 - 160 and 0 <= left <= 512 - 160
            assert r["files"]["input"].split("/")[-1] == r["files"]["ref"].split("/")[-1]
    # the task file list cuts the same box from the input view and from the reference view
    for t in thesis_S.tasks:
        files = {f["path"]: f for f in t["files"]}
        for r in t["records"]:
            if r["split"] == "train":
                fi, fr = files[r["files"]["input"]], files[r["files"]["ref"]]
                assert fi["box"] == fr["box"] == r["box"]
                assert t["angles"][fi["view"]] == r["input_angles"] and t["angles"][fr["view"]] == r["ref_angles"]


def test_references_uniform_within_45_degrees(thesis_L):
    d = np.array([np.subtract(r[0]["ref_angles"], r[0]["input_angles"]) for r in _pairs(thesis_L).values()])
    assert np.abs(d).max() <= 45.0
    # uniform on [-45, 45]: mean ~0, std ~ 90/sqrt(12) = 26.0, both tails used
    assert abs(d.mean()) < 2.5 and abs(d.std() - 90 / math.sqrt(12)) < 1.5
    assert (d < -40).mean() > 0.03 and (d > 40).mean() > 0.03


def test_held_out_patient_absent_from_train_present_in_test(thesis_L):
    train_patients = {r["source"]["patient"] for r in _train(thesis_L)}
    assert train_patients == {"1", "2", "3", "5"}
    test = [r for r in thesis_L.records if r["split"] == "test"]
    assert len(test) == 30
    assert {r["source"]["patient"] for r in test} == set(THESIS_PATIENTS)
    assert thesis_L.config["held_out"] == "4"


def test_test_groups_on_20_degree_grid_ordered_by_angle_difference(thesis_L):
    for r in (r for r in thesis_L.records if r["split"] == "test"):
        hr = r["hr_angles"]
        assert all(a % 20 == 0 for a in hr)
        assert not all(a % 24 == 0 and abs(a) <= 168 for a in hr)  # not a training input view
        assert [x["level"] for x in r["refs"]] == [1, 2, 3, 4]
        rot = [_rot_deg(hr, x["angles"]) for x in r["refs"]]
        assert all(a % 20 == 0 for x in r["refs"] for a in x["angles"])
        assert all(b > a + 5 for a, b in zip(rot, rot[1:])), rot
        assert rot[0] >= 19.999
        assert [x["rotation_deg"] for x in r["refs"]] == pytest.approx(rot, abs=1e-5)
        assert set(r["files"]) == {"HR", "ref_L1", "ref_L2", "ref_L3", "ref_L4"}


def test_default_held_out_is_last_patient_and_single_patient_holds_none():
    p = plan_refsr(["a", "b", "c"], patients=["x", "y", "x"], size=20, test_groups=0)
    assert p.config["held_out"] == "y"
    assert {r["source"]["patient"] for r in _train(p)} == {"x"}
    one = plan_refsr(["a"], patients=["x"], size=20, test_groups=0)
    assert one.config["held_out"] is None and len(_pairs(one)) == 20


def test_more_pairs_than_inputs_cycle_with_fresh_references():
    p = plan_refsr(["a", "b"], patients=["x", "y"], size="S", test_groups=0)  # one training series: 225 inputs
    pairs = _pairs(p)
    assert len(pairs) == 410
    counts = Counter(tuple(r[0]["input_angles"]) for r in pairs.values())
    assert set(counts.values()) == {1, 2} and len(counts) == 225  # first pass covers every input once
    refs = {(tuple(r[0]["input_angles"]), tuple(r[0]["ref_angles"])) for r in pairs.values()}
    assert len(refs) == 410


def test_seed_changes_choices_and_same_seed_repeats():
    a = plan_refsr(["a", "b"], patients=["x", "y"], size=30, seed=1)
    b = plan_refsr(["a", "b"], patients=["x", "y"], size=30, seed=1)
    c = plan_refsr(["a", "b"], patients=["x", "y"], size=30, seed=2)
    assert a.records == b.records
    assert [r["box"] for r in a.records if "box" in r] != [r["box"] for r in c.records if "box" in r]


def test_limit_keeps_the_first_pairs():
    full = plan_refsr(["a", "b"], patients=["x", "y"], size=50, seed=4, test_groups=2)
    lim = plan_refsr(["a", "b"], patients=["x", "y"], size=50, seed=4, test_groups=2, limit=7)
    assert sorted(_pairs(lim)) == list(range(7))
    assert all(lim_r == full_r for lim_r, full_r in zip(_train(lim), [r for r in _train(full) if r["pair"] < 7]))


def test_each_task_is_one_series_block():
    p = plan_refsr(THESIS_CTS, patients=THESIS_PATIENTS, size="S", block=8)
    for t in p.tasks:
        assert {r["source"]["series"] for r in t["records"]} == {t["series"]}
        assert len(t["angles"]) <= 2 * 8 or all(r["split"] == "test" for r in t["records"])


def test_sisr_uses_the_refsr_inputs():
    ref = plan_refsr(THESIS_CTS, patients=THESIS_PATIENTS, size="S", seed=9, test_patient="4")
    sis = plan_sisr(THESIS_CTS, patients=THESIS_PATIENTS, size="S", seed=9, test_patient="4")
    a = {i: (r[0]["source"]["series"], tuple(r[0]["input_angles"])) for i, r in _pairs(ref).items()}
    b = {i: (r[0]["source"]["series"], tuple(r[0]["angles"])) for i, r in _pairs(sis).items()}
    assert len(b) == 410 and a == b
    f = next(f for t in sis.tasks for f in t["files"] if f["lr"])
    assert f["lr"] == "pil_bicubic"


def test_xray_refs_are_other_images_and_test_images_disjoint():
    names = [f"img{i:02d}.png" for i in range(20)]
    p = plan_xray(names, seed=5, test_groups=3)
    test = [r for r in p.records if r["split"] == "test"]
    assert len(_train(p)) == 5 * 5 and len(test) == 3 and all(len(r["source"]["refs"]) == 4 for r in test)
    test_imgs = {r["source"]["HR"] for r in test} | {x for r in test for x in r["source"]["refs"]}
    assert len(test_imgs) == 15
    pairs = _pairs(p)
    assert len(pairs) == 5 and all(len(v) == 5 for v in pairs.values())
    for recs in pairs.values():
        src = recs[0]["source"]
        assert src["input"] != src["ref"]
        assert src["input"] not in test_imgs and src["ref"] not in test_imgs
    assert {r[0]["source"]["input"] for r in pairs.values()} == set(names) - test_imgs


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(size="M"), "size must be S, L"),
        (dict(image_size=64, crop=160), "crop size 160 exceeds"),
        (dict(image_size=66), "multiples of 4"),
        (dict(kernel="lanczos"), "unknown degradation kernel"),
        (dict(test_patient="9"), "not among the patients"),
        (dict(seed=-1), "seed must be"),
        (dict(limit=0), "limit must be"),
    ],
)
def test_refsr_bad_options(kwargs, match):
    with pytest.raises(ValueError, match=match):
        plan_refsr(["a", "b"], patients=["x", "y"], **kwargs)


def test_xray_too_few_images():
    with pytest.raises(ValueError, match="too few"):
        plan_xray(["a.png", "b.png", "c.png"], test_groups=1)


def test_test_views_are_never_training_inputs():
    # the 20 and 24 degree grids meet at -120, 0, 120: 9 of 324 HR views would repeat a training view
    p = plan_refsr(["a", "b"], patients=["x", "y"], size=5, test_groups=400, seed=1)
    train_views = set(input_grid())
    hrs = [tuple(r["hr_angles"]) for r in p.records if r["split"] == "test"]
    assert len(hrs) == 400 and not set(hrs) & train_views
    assert len(set(hrs)) > 200  # still spread over the grid (expected ~227 distinct of 315)
