"""Materials for ``model="physics"``: elemental compositions, HU -> density, HU -> material fractions.

Compositions are mass fractions of elements, typed from NIST SRD 126 Table 2 (Hubbell & Seltzer,
"Tables of X-Ray Mass Attenuation Coefficients and Mass Energy-Absorption Coefficients", NISTIR
5632, version 1.4, 2004), which takes the human tissues from ICRU Report 44 (1989).  The HU ->
density calibration is piecewise linear through tissue points measured by Schneider, Pedroni &
Lomax (Phys. Med. Biol. 41, 111-124, 1996), pinned to water (0 HU, 1.000 g/cm^3) and dry air
(-1000 HU, 1.205e-3 g/cm^3).  Conventions: ``docs/physics.md``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from synxray._shared.checks import check_number

__all__ = [
    "DEFAULT_BANDS_HU",
    "DENSITY_KNOTS_G_CM3",
    "DENSITY_KNOTS_HU",
    "MATERIALS",
    "DensityTable",
    "Material",
    "MaterialModel",
    "get_material",
    "hu_to_density",
]


@dataclass(frozen=True)
class Material:
    """One material: name, elemental mass fractions, nominal density and where they come from.

    Attributes
    ----------
    name : str
        Registry name (``"soft_tissue"``, ``"stainless_steel"``, ...).
    composition : dict of str to float
        Element symbol -> mass fraction; the fractions sum to 1 (normalised on construction).
    density : float
        Nominal density in g/cm^3 (used for metals and tools; tissues in a CT take their density
        from HU, see :func:`hu_to_density`).
    source : str
        Citation of the composition and density.
    """

    name: str
    composition: dict
    density: float
    source: str

    def __post_init__(self):
        total = float(sum(self.composition.values()))
        if not self.composition or total <= 0 or any(v < 0 for v in self.composition.values()):
            raise ValueError(f"material {self.name!r}: composition must be positive mass fractions")
        object.__setattr__(self, "composition", {k: float(v) / total for k, v in self.composition.items()})


_NIST_T2 = "NIST SRD 126 Table 2 (Hubbell & Seltzer 2004), composition of ICRU Report 44 (1989)"

#: Materials available by name.  Tissue compositions: NIST SRD 126 Table 2 (ICRU-44).
MATERIALS: dict[str, Material] = {
    m.name: m
    for m in [
        Material(
            "air",
            {"C": 0.000124, "N": 0.755268, "O": 0.231781, "Ar": 0.012827},
            1.205e-3,
            "NIST SRD 126 Table 2, Air, Dry (near sea level)",
        ),
        Material(
            "lung",
            {
                "H": 0.103,
                "C": 0.105,
                "N": 0.031,
                "O": 0.749,
                "Na": 0.002,
                "P": 0.002,
                "S": 0.003,
                "Cl": 0.003,
                "K": 0.002,
            },
            1.05,
            _NIST_T2 + ", Lung Tissue",
        ),
        Material(
            "adipose",
            {"H": 0.114, "C": 0.598, "N": 0.007, "O": 0.278, "Na": 0.001, "S": 0.001, "Cl": 0.001},
            0.95,
            _NIST_T2 + ", Adipose Tissue",
        ),
        Material(
            "soft_tissue",
            {
                "H": 0.102,
                "C": 0.143,
                "N": 0.034,
                "O": 0.708,
                "Na": 0.002,
                "P": 0.003,
                "S": 0.003,
                "Cl": 0.002,
                "K": 0.003,
            },
            1.06,
            _NIST_T2 + ", Tissue, Soft",
        ),
        Material(
            "bone",
            {
                "H": 0.034,
                "C": 0.155,
                "N": 0.042,
                "O": 0.435,
                "Na": 0.001,
                "Mg": 0.002,
                "P": 0.103,
                "S": 0.003,
                "Ca": 0.225,
            },
            1.92,
            _NIST_T2 + ", Bone, Cortical",
        ),
        Material(
            "cortical_bone",
            {
                "H": 0.034,
                "C": 0.155,
                "N": 0.042,
                "O": 0.435,
                "Na": 0.001,
                "Mg": 0.002,
                "P": 0.103,
                "S": 0.003,
                "Ca": 0.225,
            },
            1.92,
            _NIST_T2 + ", Bone, Cortical",
        ),
        Material("water", {"H": 0.111898, "O": 0.888102}, 1.0, "NIST SRD 126 Table 2, Water, Liquid"),
        Material("aluminium", {"Al": 1.0}, 2.699, "NIST SRD 126 Table 1, Z = 13"),
        Material("titanium", {"Ti": 1.0}, 4.54, "NIST SRD 126 Table 1, Z = 22"),
        # AISI 304 nominal (ASTM A240: Cr 18-20 %, Ni 8-10.5 %, Mn <= 2 %, Fe balance), 8.00 g/cm^3
        Material(
            "stainless_steel",
            {"Fe": 0.70, "Cr": 0.19, "Ni": 0.09, "Mn": 0.02},
            8.00,
            "AISI 304 nominal composition (ASTM A240), density 8.00 g/cm^3",
        ),
    ]
}


def get_material(name) -> Material:
    """The :class:`Material` registered as ``name``; ValueError naming the known ones otherwise."""
    if not isinstance(name, str) or name not in MATERIALS:
        raise ValueError(f"unknown material {name!r}; choose one of {', '.join(sorted(MATERIALS))}")
    return MATERIALS[name]


# HU -> density knots (HU, g/cm^3).  Schneider et al. 1996 tissue points (their CT number - 1000):
# inflated lung (-741, 0.26), adipose (-70, 0.95), the densest soft tissue (98, 1.10), the least
# dense bone (260, 1.18) and cortical bone (1376, 1.92); water (0, 1.000) and dry air (-1000,
# 1.205e-3) pinned.  Above 1376 HU the slope of their bone fit, 6.625e-4 g/cm^3 per HU.
DENSITY_KNOTS_HU = (-1000.0, -741.0, -70.0, 0.0, 98.0, 260.0, 1376.0)
DENSITY_KNOTS_G_CM3 = (1.205e-3, 0.26, 0.95, 1.00, 1.10, 1.18, 1.92)
_BONE_SLOPE = 6.625e-4

#: HU transition bands between consecutive default materials (air|lung, lung|soft_tissue,
#: soft_tissue|bone): below a band's low end all of the lower material, above its high end all of
#: the upper one, linear mixing (by mass) in between.
DEFAULT_BANDS_HU = ((-990.0, -900.0), (-600.0, -300.0), (100.0, 1000.0))


def _as_hu(hu) -> np.ndarray:
    arr = np.asarray(hu, dtype=np.float64)
    if not np.all(np.isfinite(arr)):
        raise ValueError("HU values hold NaN/inf; replace them before converting")
    return arr


def hu_to_density(hu) -> np.ndarray:
    """Mass density from HU by the piecewise-linear calibration of :data:`DENSITY_KNOTS_HU`.

    Parameters
    ----------
    hu : array_like
        Hounsfield units, any shape.

    Returns
    -------
    ndarray float64, same shape, g/cm^3: 1.205e-3 at and below -1000 HU, 1.000 at 0 HU, linear
    between the knots, the bone slope (6.625e-4 g/cm^3 per HU) above 1376 HU.
    """
    h = _as_hu(hu)
    rho = np.interp(h, DENSITY_KNOTS_HU, DENSITY_KNOTS_G_CM3)
    hi = DENSITY_KNOTS_HU[-1]
    return np.where(h > hi, DENSITY_KNOTS_G_CM3[-1] + _BONE_SLOPE * (h - hi), rho)


class DensityTable(NamedTuple):
    """Partial densities sampled in HU: ``table[m, i]`` at ``HU = hu_min + i * step`` (g/cm^3)."""

    table: np.ndarray
    hu_min: float
    step: float


def _check_number(name, v, *, positive=False, nonneg=False):
    x = check_number(v, f"{name} must be a finite number")
    if positive and x <= 0:
        raise ValueError(f"{name} must be > 0, got {v!r}")
    if nonneg and x < 0:
        raise ValueError(f"{name} must be >= 0, got {v!r}")
    return x


class MaterialModel:
    """Materials of a CT volume, from HU (default) or from a label map.

    HU model: ``partial_density(hu)[m] = rho(HU) * fraction_m(HU)`` with ``rho`` from
    :func:`hu_to_density` and fractions from linear ramps in the HU ``bands`` between consecutive
    materials (they sum to 1 at every HU).  Label model (:meth:`from_labels`): voxel label ``i`` is
    material ``names[i]`` with the HU-derived density (or the material's nominal density,
    ``density="nominal"``).

    Parameters
    ----------
    names : sequence of str
        Material names from :data:`MATERIALS`, in increasing HU order for the HU model.
    bands : sequence of (float, float), optional
        ``len(names) - 1`` HU intervals ``(lo, hi)``, ``lo < hi``, ordered and not overlapping.
        Default :data:`DEFAULT_BANDS_HU` for the four default materials.
    """

    def __init__(self, names, bands=None, *, _labels=False, _density="hu"):
        names = tuple(names) if not isinstance(names, str) else (names,)
        if len(names) == 0:
            raise ValueError("a MaterialModel needs at least one material name")
        for n in names:
            get_material(n)
        if len(set(names)) != len(names) and not _labels:
            raise ValueError(f"material names repeat in {names}; give each material once")
        self.names = names
        self.is_label_model = bool(_labels)
        self.density_mode = _density
        if _labels:
            self.bands = ()
            return
        if bands is None:
            if len(names) == 1:
                bands = ()
            elif names == ("air", "lung", "soft_tissue", "bone"):
                bands = DEFAULT_BANDS_HU
            else:
                raise ValueError("bands (len(names) - 1 HU intervals) are required for a custom HU model")
        bands = tuple((float(lo), float(hi)) for lo, hi in bands)
        if len(bands) != len(names) - 1:
            raise ValueError(f"{len(names)} materials need {len(names) - 1} HU bands, got {len(bands)}")
        prev = -math.inf
        for lo, hi in bands:
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi and lo >= prev):
                raise ValueError(f"HU bands must be finite, lo < hi, ordered and not overlapping: {bands}")
            prev = hi
        self.bands = bands

    @classmethod
    def default(cls) -> MaterialModel:
        """Air, lung, soft tissue, bone (ICRU-44) with :data:`DEFAULT_BANDS_HU`."""
        return cls(("air", "lung", "soft_tissue", "bone"), DEFAULT_BANDS_HU)

    @classmethod
    def from_labels(cls, names, *, density="hu") -> MaterialModel:
        """Label map model: voxel label ``i`` (0 <= i < len(names)) is material ``names[i]``.

        Parameters
        ----------
        names : sequence of str
            Material per label value.
        density : {"hu", "nominal"}
            ``"hu"``: the voxel's density from its HU (:func:`hu_to_density`); ``"nominal"``: each
            material's :attr:`Material.density` (for metal implants, whose HU is clipped in a CT).
        """
        if density not in ("hu", "nominal"):
            raise ValueError(f"density must be 'hu' or 'nominal', got {density!r}")
        return cls(names, _labels=True, _density=density)

    def __repr__(self):
        kind = f"labels, density={self.density_mode!r}" if self.is_label_model else f"bands={self.bands}"
        return f"MaterialModel({self.names}, {kind})"

    @property
    def materials(self) -> tuple:
        """The :class:`Material` records, in the order of :attr:`names`."""
        return tuple(MATERIALS[n] for n in self.names)

    def fractions(self, hu) -> np.ndarray:
        """Mass fraction of each material at ``hu`` (HU model): float64 (M, *hu.shape), sums to 1."""
        if self.is_label_model:
            raise ValueError("a label model has no HU fractions; pass labels to partial_density")
        h = _as_hu(hu)
        M = len(self.names)
        if M == 1:
            return np.ones((1,) + h.shape)
        # t_i: share of the materials above band i; fraction_m = t_{m-1} - t_m telescopes to 1
        t = [np.clip((h - lo) / (hi - lo), 0.0, 1.0) for lo, hi in self.bands]
        out = np.empty((M,) + h.shape)
        out[0] = 1.0 - t[0]
        for m in range(1, M - 1):
            out[m] = t[m - 1] - t[m]
        out[M - 1] = t[M - 2]
        return out

    def partial_density(self, hu, labels=None) -> np.ndarray:
        """Density of each material in each voxel, g/cm^3.

        Parameters
        ----------
        hu : array_like
            HU, any shape.
        labels : array_like of int, optional
            Label map of the same shape; required for a label model, refused otherwise.

        Returns
        -------
        ndarray float64 (M, *hu.shape): ``rho(HU) * fraction_m(HU)`` (HU model), or the voxel's
        density in the row of its label and 0 elsewhere (label model).
        """
        h = _as_hu(hu)
        if not self.is_label_model:
            if labels is not None:
                raise ValueError("labels are for a label model (MaterialModel.from_labels)")
            return hu_to_density(h)[None] * self.fractions(h)
        if labels is None:
            raise ValueError("a label model needs labels= (an integer map of the HU volume's shape)")
        lab = np.asarray(labels)
        if lab.shape != h.shape or not np.issubdtype(lab.dtype, np.integer):
            raise ValueError(f"labels must be integers of shape {h.shape}, got {lab.dtype} {lab.shape}")
        if lab.size and (lab.min() < 0 or lab.max() >= len(self.names)):
            raise ValueError(f"labels must lie in 0..{len(self.names) - 1}, got {lab.min()}..{lab.max()}")
        out = np.zeros((len(self.names),) + h.shape)
        for m, mat in enumerate(self.materials):
            sel = lab == m
            out[m][sel] = hu_to_density(h[sel]) if self.density_mode == "hu" else mat.density
        return out

    def density_table(self, hu_min=-1024.0, hu_max=3071.0, step=1.0) -> DensityTable:
        """:meth:`partial_density` sampled at ``HU = hu_min + i * step``, for a kernel's lookup.

        Parameters
        ----------
        hu_min, hu_max, step : float
            Range and spacing in HU; ``N = floor((hu_max - hu_min) / step) + 1`` samples.

        Returns
        -------
        DensityTable
            ``table`` float32 (M, N) in g/cm^3, ``hu_min``, ``step``.  A kernel clamps HU into the
            table and interpolates linearly.  For a label model every row holds the same density
            curve (``rho(HU)``, or the material's nominal density with ``density="nominal"``): the
            kernel reads the row of the voxel's label.
        """
        lo = _check_number("hu_min", hu_min)
        hi = _check_number("hu_max", hu_max)
        st = _check_number("step", step, positive=True)
        if hi <= lo:
            raise ValueError(f"hu_max ({hi}) must exceed hu_min ({lo})")
        n = int(math.floor((hi - lo) / st + 1e-9)) + 1
        hu = lo + st * np.arange(n, dtype=np.float64)
        if self.is_label_model:
            if self.density_mode == "hu":
                tab = np.broadcast_to(hu_to_density(hu), (len(self.names), n))
            else:
                tab = np.array([[m.density] * n for m in self.materials])
        else:
            tab = self.partial_density(hu)
        return DensityTable(np.ascontiguousarray(tab, dtype=np.float32), lo, st)
