"""Training pairs and their ground truth.

Two sources, both giving grayscale pairs of one fixed training size:

* ``SplatScenes``: datasets written by ``matchgs datagen run`` (docs/datagen.md, "Dataset
  layout"), read directly: images, depth, intrinsics, poses, pairs and the Gaussian features of
  each pair. Ground truth by depth warping with LoFTR's ``warp_kpts`` semantics (depth at the
  pixel, z > 0, inside the other image, relative depth consistency < ``DEPTH_EPS``).
* ``HomographyPhotos``: random homographies of photographs (exact ground truth, no Gaussians).

Convention: pixel (row i, column j) is the point (x, y) = (j, i) (the generator's and the Rust
matcher's pixel positions, the OpenCV convention). A coarse cell c covers pixels 8c .. 8c+7. The
supervision labels each fine-window pixel with its own pixel position, so the network's raw
output (upstream's "pixel index - 3.5" frame) + ``arch.OUTPUT_OFFSET`` (3.5) is the pixel
position; the export records that offset in the .mgw, and every interface reports pixel
positions.
"""
from __future__ import annotations

import glob
import json
import os
from dataclasses import dataclass
from typing import List, Optional, Tuple

import cv2
import numpy as np

DEPTH_EPS = 0.2  # LoFTR's relative depth-consistency threshold
CELL = 8

# Photographs bundled with scikit-image used for training. Held out for evaluation (and used as
# the synth default textures, so never seen in training): coffee, chelsea (= cat), rocket.
TRAIN_PHOTOS = ("astronaut", "camera", "coins", "brick", "grass", "gravel", "text", "page", "moon",
                "immunohistochemistry", "hubble_deep_field", "retina", "clock", "cell")
HELD_OUT_PHOTOS = ("coffee", "chelsea", "cat", "rocket")


def photo_rgb(name: str) -> np.ndarray:
    import skimage.data
    if name in HELD_OUT_PHOTOS:
        raise ValueError(f"{name} is held out for evaluation")
    im = getattr(skimage.data, name)()
    if im.ndim == 2:
        im = np.stack([im] * 3, -1)
    im = im[..., :3]
    if im.dtype != np.uint8:
        im = (np.clip(im.astype(np.float64) / (im.max() if im.max() > 1 else 1), 0, 1) * 255).round().astype(np.uint8)
    return np.ascontiguousarray(im)


def to_gray(rgb: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0


# ---------------------------------------------------------------------------------------------
# Photometric augmentation (paper: colour jitter, gamma, motion blur, ISO noise)
# ---------------------------------------------------------------------------------------------
def augment(img: np.ndarray, rng: np.random.Generator, strength: float = 1.0) -> np.ndarray:
    """img float32 [H, W] in [0, 1] -> augmented, quantised to 8 bits (as the matcher sees it)."""
    x = img.astype(np.float32)
    if strength > 0:
        x = x * rng.uniform(1 - 0.3 * strength, 1 + 0.3 * strength) + rng.uniform(-0.15, 0.15) * strength
        x = np.clip(x, 0, 1) ** rng.uniform(1 - 0.4 * strength, 1 + 0.6 * strength)
        if rng.random() < 0.3 * strength:  # motion blur
            k = int(rng.integers(3, 10))
            ker = np.zeros((k, k), np.float32)
            ker[k // 2, :] = 1.0 / k
            rot = cv2.getRotationMatrix2D(((k - 1) / 2, (k - 1) / 2), rng.uniform(0, 180), 1.0)
            ker = cv2.warpAffine(ker, rot, (k, k))
            ker /= max(ker.sum(), 1e-6)
            x = cv2.filter2D(x, -1, ker, borderType=cv2.BORDER_REFLECT)
        if rng.random() < 0.5 * strength:  # ISO noise: shot (signal-dependent) + read noise
            gain, read = rng.uniform(0.0, 0.003) * strength, rng.uniform(0.0, 0.01) * strength
            x = x + rng.normal(size=x.shape).astype(np.float32) * np.sqrt(gain * np.clip(x, 0, 1) + read ** 2)
    return (np.clip(x, 0, 1) * 255).round().astype(np.float32) / 255.0


# ---------------------------------------------------------------------------------------------
# Samples and ground truth
# ---------------------------------------------------------------------------------------------
@dataclass
class Sample:
    """One training pair at the training size, with its ground-truth warp."""
    image0: np.ndarray  # float32 [H, W]
    image1: np.ndarray
    source: str  # "splat" or "homography"
    H: Optional[np.ndarray] = None  # 3x3, pixel index frame, image0 -> image1
    depth0: Optional[np.ndarray] = None
    depth1: Optional[np.ndarray] = None
    K0: Optional[np.ndarray] = None
    K1: Optional[np.ndarray] = None
    T01: Optional[np.ndarray] = None  # 4x4 camera0 -> camera1
    T0: Optional[np.ndarray] = None  # 4x4 world -> camera0
    scene: int = -1
    gaussians: Optional[dict] = None  # features, voxel indices, origin, voxel size


def warp(s: Sample, pts: np.ndarray, forward: bool = True) -> Tuple[np.ndarray, np.ndarray]:
    """Warp integer pixels ``pts`` [N, 2] (x, y) of one image into the other: (p [N, 2] float, valid)."""
    H_, W_ = s.image0.shape
    if s.source == "homography":
        Hm = s.H if forward else np.linalg.inv(s.H)
        ph = np.concatenate([pts.astype(np.float64), np.ones((len(pts), 1))], 1) @ Hm.T
        z = ph[:, 2:3]
        p = ph[:, :2] / np.where(np.abs(z) < 1e-12, 1e-12, z)
        valid = (z[:, 0] > 0)
    else:
        d_src, d_dst = (s.depth0, s.depth1) if forward else (s.depth1, s.depth0)
        K_src, K_dst = (s.K0, s.K1) if forward else (s.K1, s.K0)
        T = s.T01 if forward else np.linalg.inv(s.T01)
        z0 = d_src[pts[:, 1], pts[:, 0]].astype(np.float64)
        ray = np.concatenate([pts.astype(np.float64), np.ones((len(pts), 1))], 1) @ np.linalg.inv(K_src).T
        X = ray * z0[:, None]
        X1 = X @ T[:3, :3].T + T[:3, 3]
        z1 = X1[:, 2]
        zs = np.where(z1 > 1e-9, z1, 1e-9)
        p = (X1 @ K_dst.T)[:, :2] / zs[:, None]
        valid = (z0 > 0) & (z1 > 1e-9)
    r = np.floor(p + 0.5)
    valid &= (r[:, 0] >= 0) & (r[:, 0] < W_) & (r[:, 1] >= 0) & (r[:, 1] < H_)
    if s.source != "homography":
        ri = np.clip(r, 0, [W_ - 1, H_ - 1]).astype(np.int64)
        d1 = d_dst[ri[:, 1], ri[:, 0]].astype(np.float64)
        valid &= (d1 > 0) & (np.abs(d1 - z1) < DEPTH_EPS * np.maximum(d1, 1e-12))
    return p, valid


def coarse_gt(s: Sample, with_overlap: bool = False):
    """One-to-one ground-truth coarse matches (i, j), flat cell indices. Cell i's pixel
    (8x+4, 8y+4) is warped; j is the cell of the pixel it rounds to; where several i land in one
    j, the one whose warp is nearest to j's centre (8x+3.5, 8y+3.5) is kept. ``with_overlap``
    also returns each match's :func:`overlap_weight` of that warp's offset from j's centre, in
    cells (upstream's ``COARSE_OVERLAP_WEIGHT``)."""
    H_, W_ = s.image0.shape
    hc, wc = H_ // CELL, W_ // CELL
    yy, xx = np.mgrid[0:hc, 0:wc]
    pts = np.stack([xx.ravel() * CELL + 4, yy.ravel() * CELL + 4], 1)
    p1, valid = warp(s, pts, True)
    r = np.floor(p1 + 0.5).astype(np.int64)
    j = (r[:, 1] // CELL) * wc + (r[:, 0] // CELL)
    i = np.arange(hc * wc)
    i, j, p1 = i[valid], j[valid], p1[valid]
    if s.source != "homography":  # the same cell pair seen from the other side
        q1 = np.stack([(j % wc) * CELL + 4, (j // wc) * CELL + 4], 1)
        p0b, vb = warp(s, q1, False)
        back = np.floor(p0b + 0.5).astype(np.int64)
        ib = (back[:, 1] // CELL) * wc + (back[:, 0] // CELL)
        ci, cj = i % wc, i // wc
        bi, bj = ib % wc, ib // wc
        keep = vb & (np.abs(ci - bi) <= 1) & (np.abs(cj - bj) <= 1)
        i, j, p1 = i[keep], j[keep], p1[keep]
    centre = np.stack([(j % wc) * CELL + 3.5, (j // wc) * CELL + 3.5], 1)
    dist = np.linalg.norm(p1 - centre, axis=1)
    order = np.lexsort((dist, j))
    first = np.ones(len(order), bool)
    first[1:] = j[order][1:] != j[order][:-1]
    sel = order[first]
    sel.sort()
    if with_overlap:
        return i[sel], j[sel], overlap_weight((p1[sel] - centre[sel]) / CELL)
    return i[sel], j[sel]


def overlap_weight(offset: np.ndarray) -> np.ndarray:
    """Upstream EfficientLoFTR's loss weight for a ground-truth match whose warp lies ``offset``
    [..., 2] (in grid units) from the grid point it was rounded to: the overlap area
    ``(1 - 2|dx|)(1 - 2|dy|)`` of the warped unit square and the grid cell, in [0, 1]; a warp
    that lands between two grid points (an ambiguous target) counts for little."""
    return np.clip(1.0 - 2.0 * np.abs(offset), 0.0, 1.0).prod(-1).astype(np.float32)


def fine_gt(s: Sample, i: np.ndarray, j: np.ndarray, wc: int):
    """Per window-0 pixel l of each coarse match: the inner window-1 pixel (row, col) it warps
    to, the sub-pixel residual (x, y) and validity: arrays [M, 64]."""
    M = len(i)
    ly, lx = np.divmod(np.arange(CELL * CELL), CELL)
    x0 = (i % wc)[:, None] * CELL + lx[None]
    y0 = (i // wc)[:, None] * CELL + ly[None]
    p1, valid = warp(s, np.stack([x0.ravel(), y0.ravel()], 1), True)
    p1 = p1.reshape(M, -1, 2)
    valid = valid.reshape(M, -1)
    r = np.floor(p1 + 0.5)
    col = r[..., 0] - (j % wc)[:, None] * CELL
    row = r[..., 1] - (j // wc)[:, None] * CELL
    valid &= (col >= 0) & (col < CELL) & (row >= 0) & (row < CELL)
    resid = p1 - r
    return row.astype(np.int64), col.astype(np.int64), resid.astype(np.float32), valid


def loftr_fine_gt(s: Sample, i: np.ndarray, j: np.ndarray, wc: int, window: int = 5, fine_scale: int = 2):
    """LoFTR's fine ground truth (upstream ``spvs_fine``) of coarse matches (i, j): image 0's
    point is cell i's grid point (8x, 8y), the centre of its ``window`` x ``window`` window at
    1/``fine_scale``; its warp into image 1, relative to cell j's grid point, in units of the
    window radius (``window // 2`` fine pixels): (gt [M, 2] float32, valid [M] where the warp is
    defined). Upstream's loss then keeps ``|gt|_inf < 1``."""
    p0 = np.stack([(i % wc) * CELL, (i // wc) * CELL], 1)
    p1, valid = warp(s, p0, True)
    c1 = np.stack([(j % wc) * CELL, (j // wc) * CELL], 1)
    gt = (p1 - c1) / float(fine_scale * (window // 2))
    return np.where(valid[:, None], gt, 0.0).astype(np.float32), valid


def world_points(s: Sample, i: np.ndarray, wc: int) -> np.ndarray:
    """World coordinates of the pixel (8x+4, 8y+4) of cells i of image 0 (by depth)."""
    pts = np.stack([(i % wc) * CELL + 4, (i // wc) * CELL + 4], 1)
    z = s.depth0[pts[:, 1], pts[:, 0]].astype(np.float64)
    X = (np.concatenate([pts, np.ones((len(pts), 1))], 1) @ np.linalg.inv(s.K0).T) * z[:, None]
    R, t = s.T0[:3, :3], s.T0[:3, 3]
    return (X - t) @ R  # R^T (X - t)


# ---------------------------------------------------------------------------------------------
# Sources
# ---------------------------------------------------------------------------------------------
class HomographyPhotos:
    """Random homographies of photographs: a random crop of a random photo at ``size`` (W, H)
    from a random scale, and its warp by a random similarity + perspective jitter."""

    def __init__(self, photos=TRAIN_PHOTOS, size=(320, 256), max_rotation=40.0, scale=(0.6, 1.6),
                 perspective=0.12):
        self.images = [to_gray(photo_rgb(n)) for n in photos]
        self.names = list(photos)
        self.size = size
        self.max_rotation, self.scale, self.perspective = max_rotation, scale, perspective

    def sample(self, rng: np.random.Generator) -> Sample:
        W, H = self.size
        src = self.images[int(rng.integers(len(self.images)))]
        # crop a random window (at a random zoom) of the photo to W x H
        zoom = np.exp(rng.uniform(np.log(0.8), np.log(2.0))) * max(W / src.shape[1], H / src.shape[0])
        zoom = max(zoom, max(W / src.shape[1], H / src.shape[0]))
        cw, ch = W / zoom, H / zoom
        x0 = rng.uniform(0, max(src.shape[1] - cw, 0))
        y0 = rng.uniform(0, max(src.shape[0] - ch, 0))
        A = np.array([[zoom, 0, -x0 * zoom], [0, zoom, -y0 * zoom], [0, 0, 1]])
        base = cv2.warpAffine(src, A[:2], (W, H), flags=cv2.INTER_AREA if zoom < 1 else cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_REFLECT)
        # random homography about the centre
        c = np.array([(W - 1) / 2, (H - 1) / 2])
        ang = np.deg2rad(rng.uniform(-self.max_rotation, self.max_rotation))
        sc = np.exp(rng.uniform(np.log(self.scale[0]), np.log(self.scale[1])))
        Rm = sc * np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
        corners = np.array([[0, 0], [W - 1, 0], [W - 1, H - 1], [0, H - 1]], np.float64)
        moved = (corners - c) @ Rm.T + c + rng.uniform(-0.1, 0.1, 2) * [W, H]
        moved += rng.uniform(-self.perspective, self.perspective, (4, 2)) * [W, H]
        Hm = cv2.getPerspectiveTransform(corners.astype(np.float32), moved.astype(np.float32)).astype(np.float64)
        warped = cv2.warpPerspective(base, Hm, (W, H), flags=cv2.INTER_LINEAR, borderValue=0)
        return Sample(augment(base, rng), augment(warped, rng), "homography", H=Hm)


class SplatScenes:
    """Every dataset folder given (``matchgs datagen run`` output), pairs drawn uniformly over
    scenes then pairs. Views of another size are resized to ``size`` (nearest for depth, the
    intrinsics scaled in the continuous convention)."""

    def __init__(self, roots: List[str], size=(320, 256), with_gaussians: bool = True):
        self.size = size
        self.scenes = []
        for root in roots:
            if not os.path.exists(os.path.join(root, "pairs.npy")):
                raise FileNotFoundError(f"{root}: no pairs.npy (not a finished `matchgs datagen run` dataset)")
            pairs = np.load(os.path.join(root, "pairs.npy"))
            if len(pairs) == 0:
                continue
            sc = dict(root=root, pairs=pairs, K=np.load(os.path.join(root, "intrinsics.npy")),
                      T=np.load(os.path.join(root, "poses.npy")))
            if with_gaussians and os.path.exists(os.path.join(root, "gaussians.npy")):
                rep = json.load(open(os.path.join(root, "report.json")))
                sc["features"] = np.load(os.path.join(root, "gaussians.npy"), mmap_mode="r")
                sc["voxels"] = np.load(os.path.join(root, "gaussian_voxels.npy"), mmap_mode="r")
                sc["voxel_size"] = float(_find(rep, "voxel_size"))
                sc["origin"] = np.asarray(_find(rep, "voxel_origin"), np.float64)
            self.scenes.append(sc)
        if not self.scenes:
            raise ValueError(f"no pairs in any of {roots}")
        self.n_pairs = sum(len(s["pairs"]) for s in self.scenes)

    def _view(self, sc, v: int):
        root = sc["root"]
        rgb = cv2.cvtColor(cv2.imread(os.path.join(root, "images", f"{v:06d}.png")), cv2.COLOR_BGR2RGB)
        depth = np.load(os.path.join(root, "depths", f"{v:06d}.npy"))
        K = sc["K"][v].copy()
        W, H = self.size
        if rgb.shape[1] != W or rgb.shape[0] != H:
            sx, sy = W / rgb.shape[1], H / rgb.shape[0]
            rgb = cv2.resize(rgb, (W, H), interpolation=cv2.INTER_AREA)
            depth = cv2.resize(depth, (W, H), interpolation=cv2.INTER_NEAREST)
            K[0, 0] *= sx; K[1, 1] *= sy  # noqa: E702
            K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5; K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5  # noqa: E702
        return to_gray(rgb), depth.astype(np.float32), K

    def sample(self, rng: np.random.Generator) -> Sample:
        si = int(rng.integers(len(self.scenes)))
        sc = self.scenes[si]
        pi = int(rng.integers(len(sc["pairs"])))
        a, b = (int(x) for x in sc["pairs"][pi])
        if rng.random() < 0.5:
            a, b = b, a
        im0, d0, K0 = self._view(sc, a)
        im1, d1, K1 = self._view(sc, b)
        T0, T1 = sc["T"][a], sc["T"][b]
        g = None
        if "features" in sc:
            idx = np.load(os.path.join(sc["root"], "pair_gaussians", f"{pi:06d}.npy"))
            g = dict(index=idx, features=sc["features"], voxels=sc["voxels"], origin=sc["origin"],
                     voxel_size=sc["voxel_size"])
        return Sample(augment(im0, rng), augment(im1, rng), "splat", depth0=d0, depth1=d1, K0=K0, K1=K1,
                      T01=T1 @ np.linalg.inv(T0), T0=T0, scene=si, gaussians=g)


def _find(obj, key):
    """A key anywhere in a nested JSON object (report.json groups its fields)."""
    if isinstance(obj, dict):
        if key in obj:
            return obj[key]
        for v in obj.values():
            r = _find(v, key)
            if r is not None:
                return r
    return None


def splat_roots(patterns: List[str]) -> List[str]:
    out = []
    for p in patterns:
        out += sorted(d for d in glob.glob(p) if os.path.isdir(d))
    return out
