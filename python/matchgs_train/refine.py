"""The photometric sub-pixel refinement of ``matchgs_core::refine`` in numpy (float64), step for
step: the twin that the Rust implementation is checked against (``tools/make_refine_fixtures.py``)
and the same refinement for matchers that are not the Rust CLI (``Refined``).

Each image-1 point moves to where the (2r+1)^2 patch of image 0 around its image-0 point fits
image 1 best under an affine warp, comparing zero-mean, unit-variance patches, by Gauss-Newton;
``core/src/refine.rs`` documents every step.
"""
from __future__ import annotations

import numpy as np

MAX_RADIUS = 8
MIN_TEXTURE = 1.5e-3
DAMPING = 1e-6
STEP_TOL = 1e-3


def _pixel(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    h, w = img.shape
    return img[np.clip(y, 0, h - 1), np.clip(x, 0, w - 1)]


def sample(img: np.ndarray, x: np.ndarray, y: np.ndarray):
    """Bilinear value and gradient (bilinear central differences) of ``img`` (float, ``pixel /
    255``) at (x, y), at clamped indices: (v, gx, gy), each shaped like x."""
    fx, fy = np.floor(x), np.floor(y)
    big = 1 << 40  # far outside any image: clamps like the Rust saturating index
    ix = np.clip(np.nan_to_num(fx, nan=0.0), -big, big).astype(np.int64)
    iy = np.clip(np.nan_to_num(fy, nan=0.0), -big, big).astype(np.int64)
    wx, wy = x - fx, y - fy
    p = {(r, c): _pixel(img, ix + c - 1, iy + r - 1) for r in range(4) for c in range(4)
         if not ((r in (0, 3)) and (c in (0, 3)))}

    def lerp(v00, v01, v10, v11):
        return (v00 * (1 - wx) + v01 * wx) * (1 - wy) + (v10 * (1 - wx) + v11 * wx) * wy

    dx = lambda r, c: 0.5 * (p[r, c + 1] - p[r, c - 1])  # noqa: E731
    dy = lambda r, c: 0.5 * (p[r + 1, c] - p[r - 1, c])  # noqa: E731
    v = lerp(p[1, 1], p[1, 2], p[2, 1], p[2, 2])
    gx = lerp(dx(1, 1), dx(1, 2), dx(2, 1), dx(2, 2))
    gy = lerp(dy(1, 1), dy(1, 2), dy(2, 1), dy(2, 2))
    return v, gx, gy


def refine(img0: np.ndarray, img1: np.ndarray, k0: np.ndarray, k1: np.ndarray, radius: int = 7,
           iterations: int = 8, max_shift: float = 2.0):
    """uint8 [H, W] images, pixel positions k0, k1 [N, 2] (OpenCV convention). Returns (the new
    image-1 points [N, 2], moved [N] bool)."""
    if not 1 <= radius <= MAX_RADIUS:
        raise ValueError(f"refine: radius {radius} is not in 1..{MAX_RADIUS}")
    I0 = np.asarray(img0, np.float64) / 255.0
    I1 = np.asarray(img1, np.float64) / 255.0
    k0 = np.asarray(k0, np.float64).reshape(-1, 2)
    k1 = np.asarray(k1, np.float64).reshape(-1, 2)
    N, r = len(k0), int(radius)
    out = k1.copy()
    if N == 0:
        return out, np.zeros(0, bool)
    d = np.arange(-r, r + 1, dtype=np.float64)
    uy, ux = np.meshgrid(d, d, indexing="ij")
    ux, uy = ux.ravel(), uy.ravel()  # row-major, as the Rust patch
    T = sample(I0, k0[:, :1] + ux, k0[:, 1:] + uy)[0]
    T = T - T.mean(1, keepdims=True)
    std = np.sqrt((T * T).mean(1))
    textured = std >= MIN_TEXTURE
    Tn = T / np.where(textured, std, 1.0)[:, None]

    t = k1.copy()
    A = np.tile(np.eye(2), (N, 1, 1))
    active = textured.copy()  # still iterating
    alive = textured.copy()   # no failure so far

    def take(t, A):
        X = t[:, :1] + A[:, 0, :1] * ux + A[:, 0, 1:] * uy
        Y = t[:, 1:] + A[:, 1, :1] * ux + A[:, 1, 1:] * uy
        S, gx, gy = sample(I1, X, Y)
        m = S.mean(1, keepdims=True)
        sd = np.sqrt(((S - m) ** 2).mean(1, keepdims=True))
        return S, gx, gy, m, sd

    def zncc(S, m, sd):
        with np.errstate(invalid="ignore", divide="ignore"):
            z = (Tn * (S - m)).mean(1) / sd[:, 0]
        return np.where(sd[:, 0] > 0, z, -1.0)

    S, gx, gy, m, sd = take(t, A)
    z_start = zncc(S, m, sd)
    u = np.stack([ux, uy], 1) / r
    for _ in range(iterations):
        alive &= ~(active & ~(sd[:, 0] > 0))
        active &= alive
        if not active.any():
            break
        with np.errstate(invalid="ignore", divide="ignore"):
            inv_s = 1.0 / sd
        gxs, gys = gx * inv_s, gy * inv_s
        J = np.stack([gxs, gys, gxs * u[:, 0], gxs * u[:, 1], gys * u[:, 0], gys * u[:, 1]], -1)
        J = J - J.mean(1, keepdims=True)
        e = (S - m) * inv_s - Tn
        H = np.einsum("npi,npj->nij", J, J)
        g = np.einsum("npi,np->ni", J, e)
        tr = np.trace(H, axis1=1, axis2=2)
        ok = np.isfinite(tr) & (tr > 0)
        H = H + (DAMPING * np.where(ok, tr, 1.0) / 6.0)[:, None, None] * np.eye(6)
        step = np.zeros((N, 6))
        for n in np.nonzero(active & ok)[0]:
            try:
                L = np.linalg.cholesky(H[n])
            except np.linalg.LinAlgError:
                ok[n] = False
                continue
            step[n] = np.linalg.solve(L.T, np.linalg.solve(L, g[n]))
        ok &= np.isfinite(step).all(1)
        alive &= ~(active & ~ok)
        active &= alive
        t = np.where(active[:, None], t - step[:, :2], t)
        A = np.where(active[:, None, None], A - step[:, 2:].reshape(N, 2, 2) / r, A)
        S2, gx2, gy2, m2, sd2 = take(t, A)
        sel = active[:, None]
        S, gx, gy = np.where(sel, S2, S), np.where(sel, gx2, gx), np.where(sel, gy2, gy)
        m, sd = np.where(sel, m2, m), np.where(sel, sd2, sd)
        active &= ~((np.abs(step[:, 0]) < STEP_TOL) & (np.abs(step[:, 1]) < STEP_TOL))
    z_end = zncc(S, m, sd)
    shift2 = ((t - k1) ** 2).sum(1)
    det = A[:, 0, 0] * A[:, 1, 1] - A[:, 0, 1] * A[:, 1, 0]
    with np.errstate(invalid="ignore"):
        keep = alive & np.isfinite(t).all(1) & (shift2 < max_shift ** 2) & (det > 0.25) & (det < 4.0) \
            & (z_end >= z_start)
    out[keep] = t[keep]
    return out, keep


class Refined:
    """Any matcher (``matchers.py``) followed by :func:`refine` on its image-1 points."""

    def __init__(self, inner, radius: int = 7, name: str = None):
        self.inner, self.radius = inner, int(radius)
        self.name = name or f"{inner.name} refine={radius}"
        self.last_reported_ms = None

    def match(self, img0, img1):
        k0, k1, conf = self.inner.match(img0, img1)
        self.last_reported_ms = getattr(self.inner, "last_reported_ms", None)
        if len(k0) == 0:
            return k0, k1, conf
        k1, _ = refine(img0, img1, k0, k1, self.radius)
        return k0, k1, conf
