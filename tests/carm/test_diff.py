"""Gradients of the ray-driven projector (issue 11): gradcheck in float64, finite differences on the chest CT."""

import numpy as np
import pytest
import torch

from synxray.carm.geometry import Geometry
from synxray.carm.pose import FIELDS, Pose, render
from synxray.carm.rays import RayProjector

SPACING = (1.0, 1.2, 0.9)


def _mu(rng):
    mu = np.zeros((8, 9, 10))
    mu[1:7, 1:8, 2:9] = rng.random((6, 7, 7)) * 0.05
    return mu


def _geometry(projection):
    return Geometry(
        detector_shape=(4, 5),
        pixel_pitch=(2.0, 2.0),
        sid=60.0,
        sdd=100.0,
        primary=20.0,
        secondary=10.0,
        inplane=5.0,
        principal_point=(0.5, -0.3),
        projection=projection,
    )


@pytest.mark.parametrize("projection", ["cone", "parallel"])
@pytest.mark.parametrize("method", ["trilinear", "siddon"])
def test_gradcheck_pose(device, method, projection):
    mu = _mu(np.random.default_rng(0))
    g = _geometry(projection)
    proj = RayProjector(mu=mu, spacing=SPACING, method=method, step=0.37, pixel_samples=2, device=device)
    pose = Pose.from_geometry(g, mu.shape, SPACING, requires_grad=True)
    names = FIELDS if projection == "cone" else FIELDS[:4]  # sid/sdd do not enter a parallel view
    params = tuple(getattr(pose, k) for k in names)

    def f(*vals):
        kw = pose.tensors()
        kw.update(dict(zip(names, vals)))
        return render(proj, Pose(g, **kw))

    assert torch.autograd.gradcheck(f, params, eps=1e-6, atol=1e-6, rtol=1e-4)
    # the gradient is not trivially zero
    out = f(*params).sum()
    grads = torch.autograd.grad(out, params)
    assert all(float(x.abs().max()) > 1e-4 for x in grads)


@pytest.mark.parametrize("method", ["trilinear", "siddon"])
def test_gradcheck_volume(device, method):
    mu = _mu(np.random.default_rng(1))
    g = _geometry("cone")
    proj = RayProjector(mu=mu, spacing=SPACING, method=method, step=0.37, device=device)
    pose = Pose.from_geometry(g, mu.shape, SPACING)
    m = torch.tensor(mu, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: render(proj, pose, mu=x), (m,), eps=1e-6, atol=1e-7)
    # voxels in the outer (zero) shell get gradient too: the march box is the full volume
    (gm,) = torch.autograd.grad(render(proj, pose, mu=m).sum(), m)
    assert float(gm[0].abs().sum()) > 0 or float(gm[-1].abs().sum()) > 0


def _chest():
    import synxray
    from tests.datasets.test_dataset_real import _fetch

    vol = synxray.load_ct(str(_fetch("chest-ct-dicom")), view="ap")
    return vol.hu[::4, ::4, ::4].copy(), tuple(4 * s for s in vol.spacing)


@pytest.fixture(scope="module")
def chest():
    return _chest()


@pytest.mark.parametrize("method", ["trilinear", "siddon"])
def test_gradient_matches_central_differences_on_chest_ct(chest, method):
    hu, sp = chest
    g = Geometry(
        detector_shape=(24, 24),
        pixel_pitch=(16.0, 16.0),
        sid=750.0,
        sdd=1200.0,
        primary=25.0,
        secondary=-12.0,
        inplane=4.0,
    )
    proj = RayProjector(hu, spacing=sp, method=method, device="cpu")
    w = torch.from_numpy(np.random.default_rng(2).normal(size=g.detector_shape))
    pose = Pose.from_geometry(g, proj.shape, proj.spacing, requires_grad=True)
    loss = (w * render(proj, pose)).sum()
    grads = torch.autograd.grad(loss, pose.parameters())
    # the integral is piecewise smooth (kinks where a ray meets a voxel edge; about 1e-4 degree apart here),
    # so the difference step must be small; the sums are float64 and the volume does not move
    steps = dict.fromkeys(FIELDS, 1e-5)
    with torch.no_grad():
        for name, grad in zip(FIELDS, grads):
            base = getattr(pose, name).detach()
            for idx in range(base.numel()):
                e = torch.zeros_like(base).reshape(-1)
                e[idx] = steps[name]
                e = e.reshape(base.shape)
                vals = []
                for sign in (1, -1):
                    kw = {k: v.detach() for k, v in pose.tensors().items()}
                    kw[name] = base + sign * e
                    vals.append(float((w * render(proj, Pose(g, **kw))).sum()))
                fd = (vals[0] - vals[1]) / (2 * steps[name])
                an = float(grad.reshape(-1)[idx])
                assert abs(an - fd) <= 1e-3 * abs(fd) + 1e-6, (name, idx, an, fd)
