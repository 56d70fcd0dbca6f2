"""The numpy twin of the photometric refinement (matchgs_train.refine) on a texture rendered
under a known affine map: it finds the true image-1 points from perturbed ones, ignores gain and
bias, leaves flat and broken matches alone, and refuses a bad radius."""
import numpy as np
import pytest

from matchgs_train.refine import Refined, refine

M = np.array([[1.09, -0.13], [0.10, 1.07]])
C = np.array([-3.3, 2.6])


def texture(x, y, seed=7, w=96, h=80):
    r = np.random.default_rng(seed)
    cx, cy = r.uniform(0, w, 600), r.uniform(0, h, 600)
    s, a = r.uniform(1.5, 7.5, 600), r.uniform(-1, 1, 600)
    v = (a * np.exp(-((x[..., None] - cx) ** 2 + (y[..., None] - cy) ** 2) / (2 * s * s))).sum(-1)
    return 0.5 + 0.25 * np.tanh(v)


def pair(gain=1.0, bias=0.0, w=96, h=80):
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    img0 = np.round(texture(x, y) * 255).astype(np.uint8)
    q = np.linalg.solve(M, np.stack([x.ravel() - C[0], y.ravel() - C[1]]))
    v = gain * texture(q[0].reshape(h, w), q[1].reshape(h, w)) + bias
    img1 = np.round(np.clip(v, 0, 1) * 255).astype(np.uint8)
    g = np.mgrid[20:60:6, 20:76:6]
    k0 = np.stack([g[1].ravel(), g[0].ravel()], 1).astype(np.float64)
    return img0, img1, k0, k0 @ M.T + C


@pytest.mark.parametrize("gain,bias", [(1.0, 0.0), (0.55, 0.2)])
def test_finds_the_truth(gain, bias):
    img0, img1, k0, truth = pair(gain, bias)
    start = truth + np.random.default_rng(1).uniform(-0.8, 0.8, truth.shape)
    new, moved = refine(img0, img1, k0, start)
    err = np.linalg.norm(new - truth, axis=1)
    assert np.median(np.linalg.norm(start - truth, axis=1)) > 0.4
    assert moved.mean() > 0.9 and np.median(err) < 0.07, (moved.mean(), np.median(err))


def test_leaves_flat_and_broken_matches_alone():
    flat = np.full((64, 64), 90, np.uint8)
    k = np.array([[30.0, 30.0]])
    new, moved = refine(flat, flat, k, k + [1.2, -0.3])
    assert not moved.any() and np.array_equal(new, k + [1.2, -0.3])
    img0, img1, k0, truth = pair()
    bad = np.array([[np.nan, 40.0], [np.inf, -np.inf], [1e30, -1e30]])
    new, moved = refine(img0, img1, k0[:3], bad)
    assert not moved.any()
    with pytest.raises(ValueError):
        refine(img0, img1, k0, truth, radius=9)


def test_refined_wraps_a_matcher():
    img0, img1, k0, truth = pair()
    start = truth + 0.6

    class Fixed:
        name = "fixed"

        def match(self, a, b):
            return k0, start, np.ones(len(k0))

    m = Refined(Fixed(), 7)
    a, b, c = m.match(img0, img1)
    assert m.name == "fixed refine=7" and np.array_equal(a, k0) and len(c) == len(k0)
    assert np.median(np.linalg.norm(b - truth, axis=1)) < 0.07
