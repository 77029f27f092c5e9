"""X-ray physics for ``model="physics"``: materials from HU, NIST attenuation, tube spectra, detector and noise.

Conventions, units and sources: ``docs/physics.md``.
"""

from .attenuation import ENERGY_RANGE_KEV, mass_attenuation, muen_air
from .detector import (
    Detection,
    add_electronic_noise,
    add_quantum_noise,
    auto_window,
    detect,
    detector_blur,
    fluoroscopy,
    gaussian_mtf,
    log_image,
    radiograph,
    scatter,
    to_uint8,
    window,
)
from .materials import (
    DEFAULT_BANDS_HU,
    MATERIALS,
    DensityTable,
    Material,
    MaterialModel,
    get_material,
    hu_to_density,
)
from .spectrum import SPEKPY_KVP_RANGE, Spectrum

__all__ = [
    "DEFAULT_BANDS_HU",
    "ENERGY_RANGE_KEV",
    "MATERIALS",
    "SPEKPY_KVP_RANGE",
    "DensityTable",
    "Detection",
    "Material",
    "MaterialModel",
    "Spectrum",
    "add_electronic_noise",
    "add_quantum_noise",
    "auto_window",
    "detect",
    "detector_blur",
    "fluoroscopy",
    "gaussian_mtf",
    "get_material",
    "hu_to_density",
    "log_image",
    "mass_attenuation",
    "muen_air",
    "radiograph",
    "scatter",
    "to_uint8",
    "window",
]
