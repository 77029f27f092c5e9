"""The README figure ``docs/physics.png``: one chest CT view in every model.

Panels: top row the thesis ``lut`` model, then ``physics`` at 70 and 120 kVp without noise; bottom
row ``attenuation`` (mu from HU, one line integral), then the two ``physics`` views with Poisson
quantum and electronic noise (2 photons) at 0.005 mAs (a low fluoroscopy-frame dose; the same mAs gives 70 kVp far fewer
photons).  Volume: the fetched chest CT (``synxray fetch-example chest-ct-nifti``), resampled to
256^3; AP view, cone beam SID 750 / SDD 1200 mm, 256^2 pixels of 2.2 mm.  Display: ``lut`` as
``clip(I, 0, 255)``; ``attenuation`` and ``physics`` in the radiograph look (-log(I/I0), bone
bright), each noise-free image windowed at its 0.5 / 99.5 percentiles and its noisy twin shown in
the same window.  SpekPy spectra, 2.5 mm Al, default material model (air, lung, soft tissue, bone).

Run from the repository root::

    python docs/physics_figure.py [-o docs/physics.png]
"""

import argparse
import sys
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.bench_physics_projection import chest_256  # noqa: E402
from synxray.carm.geometry import Geometry  # noqa: E402

GEOM = Geometry(detector_shape=(256, 256), pixel_pitch=(2.2, 2.2), sid=750.0, sdd=1200.0)
MAS_NOISY = 0.005


def _u8(x, lo, hi):
    return np.round(255.0 * np.clip((x - lo) / (hi - lo), 0.0, 1.0)).astype(np.uint8)


def panels():
    from synxray.carm.physics import default_spectrum
    from synxray.carm.projector import render_carm
    from synxray.ct.volume import hu_to_gray

    data = chest_256()
    if data is None:
        raise SystemExit("fetch the chest CT first: synxray fetch-example chest-ct-nifti")
    hu, sp = data
    lut = render_carm(hu_to_gray(hu), GEOM, model="lut", spacing=sp, device="cpu").image.numpy()
    att = render_carm(hu, GEOM, model="attenuation", spacing=sp, device="cpu").integral.numpy()
    clean, noisy = (
        [("lut (thesis)", np.clip(lut, 0, 255).astype(np.uint8))],
        [("attenuation", _u8(att, *np.percentile(att, [0.5, 99.5])))],
    )
    for kvp in (70.0, 120.0):
        kw = dict(model="physics", spacing=sp, device="cpu", spectrum=default_spectrum(kvp), look="log")
        p = render_carm(hu, GEOM, **kw).integral.numpy()
        lo, hi = np.percentile(p, [0.5, 99.5])
        clean.append((f"physics {kvp:g} kVp", _u8(p, lo, hi)))
        pn = render_carm(hu, GEOM, mas=MAS_NOISY, noise={"quantum": True, "electronic": 2.0}, seed=0, **kw)
        noisy.append((f"{kvp:g} kVp, {MAS_NOISY:g} mAs, noise", _u8(pn.integral.numpy(), lo, hi)))
    return [clean, noisy]


def compose(rows, pad=6, label=16):
    tile = 256
    w = 3 * tile + 4 * pad
    h = len(rows) * (tile + label + pad) + pad
    sheet = Image.new("L", (w, h), 255)
    draw = ImageDraw.Draw(sheet)
    for r, row in enumerate(rows):
        for c, (name, img) in enumerate(row):
            x = pad + c * (tile + pad)
            y = pad + r * (tile + label + pad)
            draw.text((x + 2, y + 1), name, fill=0)
            sheet.paste(Image.fromarray(img), (x, y + label))
    return sheet


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-o", "--output", default=str(Path(__file__).with_name("physics.png")))
    args = ap.parse_args(argv)
    compose(panels()).save(args.output, optimize=True)
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
