"""Offline evaluation protocols for MatchGS matchers (python/matchgs_train/EVAL.md).

Every protocol takes a list of matchers (``matchers.py``) and runs them on exactly the same
inputs in the same run:

* :func:`eval_motorcycle`  Middlebury 2014 Motorcycle (scikit-image): GT disparity PCK/EPE and the
  relative pose error against the calibrated rig.
* :func:`eval_homography`  HPatches-style synthetic homographies of held-out scikit-image photos:
  corner-error AUC@3/5/10 px.
* :func:`eval_dataset`     relative pose AUC@5/10/20 (LoFTR protocol) on a ``matchgs datagen``
  dataset folder.

:func:`evaluate_all` runs several of them and returns one JSON-able dict; :func:`to_markdown`
renders it. CLI: ``python -m matchgs_train.evaluate --help``.
"""
from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import platform
import sys
import zlib
from typing import Dict, List, Optional, Sequence, Tuple, Union

import cv2
import numpy as np

if __package__ in (None, ""):  # `python python/matchgs_train/evaluate.py`
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    from matchgs_train import metrics as M  # type: ignore  # noqa: E402
    from matchgs_train.matchers import MgwMatcher, SiftMatcher, TorchMatcher, timed_match  # type: ignore  # noqa: E402
else:
    from . import metrics as M
    from .matchers import MgwMatcher, SiftMatcher, TorchMatcher, timed_match

_PY_DIR = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

__all__ = [
    "MOTORCYCLE_SIZE", "MOTORCYCLE_CALIB", "motorcycle_data", "motorcycle_K", "motorcycle_T_0to1", "eval_motorcycle",
    "HOMOGRAPHY_SIZE", "HOMOGRAPHY_PHOTOS", "HOMOGRAPHY_SEED", "ROTATION_DEG", "SCALE_RANGE", "TRANSLATION_FRAC",
    "PERSPECTIVE_FRAC", "GAMMA_RANGE", "GAIN_RANGE", "BIAS_RANGE", "NOISE_SIGMA", "RANSAC_MAX_MATCHES",
    "load_photo", "random_homography", "photometric", "homography_pair", "homography_pairs", "eval_homography",
    "load_dataset", "scale_intrinsics", "eval_dataset", "evaluate_all", "to_markdown", "machine_info", "main",
]

# ----------------------------------------------------------------------------------------------
# Shared helpers
# ----------------------------------------------------------------------------------------------


def to_gray_u8(img: np.ndarray) -> np.ndarray:
    """RGB(A) or gray image -> uint8 gray: ``round(skimage.color.rgb2gray(rgb) * 255)`` for colour
    (ITU-R 709 luma of the [0, 1] values), the image itself for uint8 gray."""
    img = np.asarray(img)
    if img.ndim == 2:
        if img.dtype == np.uint8:
            return img.copy()
        g = img.astype(np.float64)
        if np.issubdtype(img.dtype, np.integer):
            g = g / np.iinfo(img.dtype).max
        return np.clip(np.round(g * 255.0), 0, 255).astype(np.uint8)
    from skimage.color import rgb2gray

    return np.clip(np.round(rgb2gray(img[..., :3]) * 255.0), 0, 255).astype(np.uint8)


def resize_u8(img: np.ndarray, w: int, h: int) -> np.ndarray:
    """``cv2.resize`` to (w, h): INTER_AREA when shrinking (both sides), INTER_LINEAR otherwise."""
    if img.shape[1] == w and img.shape[0] == h:
        return img.copy()
    interp = cv2.INTER_AREA if (w <= img.shape[1] and h <= img.shape[0]) else cv2.INTER_LINEAR
    return cv2.resize(img, (w, h), interpolation=interp)


def to_original(k: np.ndarray, src_wh: Tuple[int, int], dst_wh: Tuple[int, int]) -> np.ndarray:
    """Pixel-centre rescale of pixel-index keypoints from a ``src_wh`` image to ``dst_wh``:
    ``x' = (x + 0.5) * W'/W - 0.5`` (same for y)."""
    s = np.array([dst_wh[0] / src_wh[0], dst_wh[1] / src_wh[1]])
    return (np.asarray(k, dtype=np.float64) + 0.5) * s[None] - 0.5


def _unique_names(matchers) -> List[str]:
    names, seen = [], {}
    for m in matchers:
        n = str(getattr(m, "name", type(m).__name__))
        if n in seen:
            seen[n] += 1
            n = f"{n}#{seen[n]}"
        else:
            seen[n] = 1
        names.append(n)
    return names


def _mean(v) -> float:
    v = [x for x in v if x is not None]
    return float(np.mean(v)) if v else float("nan")


def _median(v) -> float:
    v = np.asarray([x for x in v if x is not None], dtype=np.float64)
    return float(np.median(v)) if v.size else float("nan")


class _Progress:
    """One line per pair on stderr (tqdm's ``write`` if tqdm is installed, so bars stay intact)."""

    def __init__(self, label: str, total: int, verbose: bool):
        self.label, self.total, self.verbose, self.k = label, total, verbose, 0
        try:
            from tqdm import tqdm  # type: ignore

            self._write = tqdm.write
        except Exception:  # noqa: BLE001
            self._write = None

    def __call__(self, text: str) -> None:
        self.k += 1
        if not self.verbose:
            return
        line = f"[{self.label} {self.k}/{self.total}] {text}"
        if self._write is not None:
            self._write(line, file=sys.stderr)
        else:
            print(line, file=sys.stderr, flush=True)


# ----------------------------------------------------------------------------------------------
# 1. Middlebury 2014 Motorcycle (scikit-image)
# ----------------------------------------------------------------------------------------------
MOTORCYCLE_SIZE = (704, 480)  # network (W, H); the original is 741 x 500
# Calibration of the x4-downsampled images, from the docstring of skimage.data.stereo_motorcycle
# (Middlebury's calib.txt / 4): f, principal point of the left camera, "principal point dx" =
# doffs (cx_right - cx_left), baseline. Used as given (no half-pixel correction for the x4
# downsampling: Middlebury's own pixel convention is not stated).
MOTORCYCLE_CALIB = dict(f=994.978, cx=311.193, cy=254.877, doffs=31.086, baseline_mm=193.001)


def motorcycle_data():
    """``(left_u8, right_u8, disp)`` at the original 741x500: gray uint8
    (``round(rgb2gray * 255)``) and the float GT left disparity (``x_R = x_L - d``; invalid = inf)."""
    import skimage.data

    left, right, disp = skimage.data.stereo_motorcycle()
    disp = np.asarray(disp, dtype=np.float64)
    if disp.ndim == 3:
        disp = disp[..., 0]
    return to_gray_u8(left), to_gray_u8(right), disp


def motorcycle_K() -> Tuple[np.ndarray, np.ndarray]:
    """``(K_left, K_right)``: ``K_right.cx = K_left.cx + doffs`` (Middlebury rig)."""
    c = MOTORCYCLE_CALIB
    K0 = np.array([[c["f"], 0, c["cx"]], [0, c["f"], c["cy"]], [0, 0, 1]], dtype=np.float64)
    K1 = K0.copy()
    K1[0, 2] += c["doffs"]
    return K0, K1


def motorcycle_T_0to1() -> np.ndarray:
    """Left -> right camera: R = I, t = (-baseline, 0, 0) (the right camera sits at +x)."""
    T = np.eye(4)
    T[0, 3] = -MOTORCYCLE_CALIB["baseline_mm"] / 1000.0
    return T


def eval_motorcycle(matchers, size: Tuple[int, int] = MOTORCYCLE_SIZE, pck_px: Sequence[float] = (1, 3, 5),
                    verbose: bool = True) -> dict:
    """Matches on the Motorcycle pair resized to ``size`` (INTER_AREA), mapped back to 741x500 with
    the pixel-centre convention, scored against the GT disparity (:func:`metrics.stereo_correct`,
    validity at the rounded left pixel) and by the LoFTR relative pose error against R = I,
    t = -x (K from the skimage docstring, :data:`MOTORCYCLE_CALIB`)."""
    left, right, disp = motorcycle_data()
    H0, W0 = left.shape
    w, h = size
    n0, n1 = resize_u8(left, w, h), resize_u8(right, w, h)
    K0, K1 = motorcycle_K()
    T = motorcycle_T_0to1()
    names = _unique_names(matchers)
    prog = _Progress("motorcycle", len(matchers), verbose)
    methods = {}
    for name, m in zip(names, matchers):
        k0, k1, conf, wall, rep = timed_match(m, n0, n1)
        k0o = to_original(k0, (w, h), (W0, H0))
        k1o = to_original(k1, (w, h), (W0, H0))
        valid, dx, dy = M.stereo_errors(k0o, k1o, disp)
        nv = int(valid.sum())
        r = {"matches": int(len(k0)), "valid": nv, "valid_frac": nv / len(k0) if len(k0) else 0.0}
        for t in pck_px:
            _, corr = M.stereo_correct(k0o, k1o, disp, t)
            r[f"pck@{t:g}"] = float(corr.sum() / nv) if nv else 0.0
            r[f"correct@{t:g}"] = int(corr.sum())
        epe = np.hypot(dx[valid], dy[valid])
        r["median_epe"] = float(np.median(epe)) if nv else float("nan")
        r["mean_epe"] = float(np.mean(epe)) if nv else float("nan")
        r.update(M.pose_error(k0o, k1o, K0, K1, T))
        r["wall_ms"] = wall
        r["reported_ms"] = rep
        methods[name] = r
        prog(f"{name}: {r['matches']} matches, PCK@3 {r.get('pck@3', float('nan')):.3f}, "
             f"pose err {r['err']:.2f} deg, {wall:.0f} ms")
    return {
        "set": "motorcycle",
        "params": {"size": list(size), "original_size": [W0, H0], "calib": MOTORCYCLE_CALIB,
                   "pck_px": list(pck_px), "ransac": {"thr_px": 0.5, "conf": 0.99999},
                   "K0": K0.tolist(), "K1": K1.tolist(), "T_0to1": T.tolist()},
        "methods": methods,
    }


# ----------------------------------------------------------------------------------------------
# 2. Synthetic homographies (HPatches-style) of held-out scikit-image photographs
# ----------------------------------------------------------------------------------------------
HOMOGRAPHY_SIZE = (640, 480)                 # (W, H) of both images
HOMOGRAPHY_PHOTOS = ("coffee", "rocket", "chelsea")
HOMOGRAPHY_SEED = 20240611
ROTATION_DEG = 30.0                          # uniform in [-30, 30] degrees, about the image centre
SCALE_RANGE = (0.7, 1.4)                     # log-uniform
TRANSLATION_FRAC = 0.10                      # uniform in +-10 % of W (x) and of H (y)
PERSPECTIVE_FRAC = 0.10                      # each corner: uniform in +-10 % of W (x) and of H (y)
GAMMA_RANGE = (0.7, 1.4)                     # log-uniform, v -> v ** gamma (v in [0, 1])
GAIN_RANGE = (0.8, 1.25)                     # log-uniform
BIAS_RANGE = (-0.08, 0.08)                   # uniform, fraction of the [0, 1] range
NOISE_SIGMA = 2.0 / 255.0                    # Gaussian, fraction of the [0, 1] range
RANSAC_MAX_MATCHES = 1000
HOMOGRAPHY_RANSAC_PX = 3.0
HOMOGRAPHY_AUC_PX = (3, 5, 10)
HOMOGRAPHY_PREC_PX = (1, 3, 5)
RANSAC_ORDERS = 10                           # extra RANSAC runs per pair, on shuffled input orders


def load_photo(photo: Union[str, np.ndarray], size: Tuple[int, int] = HOMOGRAPHY_SIZE) -> np.ndarray:
    """Image 0 of a pair: ``photo`` (a ``skimage.data`` name or an array) in gray uint8, resized
    (aspect kept) so that it covers ``size`` -- for a landscape photo at least 4:3, the shorter
    side becomes 480 -- with ``round`` of the scaled sides, then centre-cropped to ``size``."""
    if isinstance(photo, str):
        import skimage.data

        photo = getattr(skimage.data, photo)()
    g = to_gray_u8(photo)
    W, H = size
    h, w = g.shape
    s = max(H / h, W / w)
    nw, nh = max(W, int(round(w * s))), max(H, int(round(h * s)))
    r = resize_u8(g, nw, nh)
    x0, y0 = (nw - W) // 2, (nh - H) // 2
    return np.ascontiguousarray(r[y0:y0 + H, x0:x0 + W])


def random_homography(w: int, h: int, rng: np.random.Generator) -> np.ndarray:
    """A random H (image-0 pixel index -> image-1 pixel index), drawn in this order: angle
    U(-ROTATION_DEG, ROTATION_DEG); scale exp(U(log SCALE_RANGE)); translation
    (U(+-TRANSLATION_FRAC) * w, U(+-TRANSLATION_FRAC) * h); corner jitter [4, 2] of
    U(+-PERSPECTIVE_FRAC) * (w, h). The corners (0,0), (w-1,0), (w-1,h-1), (0,h-1) are moved by the
    similarity about the centre ((w-1)/2, (h-1)/2), then jittered; H =
    ``cv2.getPerspectiveTransform(corners, moved)``."""
    a = math.radians(rng.uniform(-ROTATION_DEG, ROTATION_DEG))
    s = math.exp(rng.uniform(math.log(SCALE_RANGE[0]), math.log(SCALE_RANGE[1])))
    t = rng.uniform(-TRANSLATION_FRAC, TRANSLATION_FRAC, 2) * np.array([w, h])
    jit = rng.uniform(-PERSPECTIVE_FRAC, PERSPECTIVE_FRAC, (4, 2)) * np.array([w, h])[None]
    src = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], dtype=np.float64)
    c = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    R = s * np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    dst = (src - c) @ R.T + c + t + jit
    return cv2.getPerspectiveTransform(src.astype(np.float32), dst.astype(np.float32)).astype(np.float64)


def photometric(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Seeded photometric change of a uint8 image, drawn in this order: gamma (log-uniform
    GAMMA_RANGE), gain (log-uniform GAIN_RANGE), bias (uniform BIAS_RANGE), then a Gaussian noise
    field of sigma NOISE_SIGMA; ``v -> gain * v ** gamma + bias + noise`` on v = u8 / 255, clipped
    to [0, 1] and rounded back to uint8 (applied to every pixel, the black border included)."""
    gamma = math.exp(rng.uniform(math.log(GAMMA_RANGE[0]), math.log(GAMMA_RANGE[1])))
    gain = math.exp(rng.uniform(math.log(GAIN_RANGE[0]), math.log(GAIN_RANGE[1])))
    bias = rng.uniform(*BIAS_RANGE)
    noise = rng.normal(0.0, NOISE_SIGMA, img.shape)
    v = img.astype(np.float64) / 255.0
    v = gain * v ** gamma + bias + noise
    return np.clip(np.round(v * 255.0), 0, 255).astype(np.uint8)


def homography_pair(photo: Union[str, np.ndarray], rng: np.random.Generator,
                    size: Tuple[int, int] = HOMOGRAPHY_SIZE) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(img0, img1, H)``: img0 = :func:`load_photo`; H = :func:`random_homography`; img1 =
    ``cv2.warpPerspective(img0, H, size)`` (bilinear, zero border) followed by
    :func:`photometric`. H maps img0 pixel indices to img1 pixel indices."""
    img0 = load_photo(photo, size)
    w, h = size
    H = random_homography(w, h, rng)
    warped = cv2.warpPerspective(img0, H, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                                 borderValue=0)
    img1 = photometric(warped, rng)
    return img0, img1, H


def pair_rng(seed: int, photo: str, k: int) -> np.random.Generator:
    """The generator of pair ``k`` of ``photo``: ``default_rng([seed, crc32(photo), k])``, so a pair
    does not depend on which other photos or how many pairs are evaluated."""
    return np.random.default_rng([int(seed), zlib.crc32(photo.encode()), int(k)])


def homography_pairs(photos=HOMOGRAPHY_PHOTOS, pairs_per_photo: int = 10, seed: int = HOMOGRAPHY_SEED,
                     size: Tuple[int, int] = HOMOGRAPHY_SIZE):
    """Yields ``(label, img0, img1, H)`` for the evaluation set (photo-major order)."""
    for photo in photos:
        for k in range(pairs_per_photo):
            img0, img1, H = homography_pair(photo, pair_rng(seed, photo, k), size)
            yield f"{photo}#{k}", img0, img1, H


def eval_homography(matchers, photos: Sequence[str] = HOMOGRAPHY_PHOTOS, pairs_per_photo: int = 10,
                    seed: int = HOMOGRAPHY_SEED, size: Tuple[int, int] = HOMOGRAPHY_SIZE,
                    verbose: bool = True) -> dict:
    """Per pair and method: matches, precision@1/3/5 px of the raw matches (``||H k0 - k1|| < t``;
    0 for a pair without matches), then the top-:data:`RANSAC_MAX_MATCHES` matches by confidence
    into ``cv2.findHomography(k0, k1, cv2.RANSAC, 3.0, confidence=0.99999)`` (< 4 matches =
    failure) and the corner error (:func:`metrics.homography_corner_error`, inf on failure).
    Summary: mean matches, mean precisions, AUC@3/5/10 px of the corner errors, median corner
    error, failures; and, as a diagnostic, the median corner error of
    :func:`metrics.oracle_homography` (least squares on the ground-truth inliers)."""
    names = _unique_names(matchers)
    per = {n: [] for n in names}
    w, h = size
    total = len(photos) * pairs_per_photo
    prog = _Progress("homography", total, verbose)
    for label, img0, img1, H in homography_pairs(photos, pairs_per_photo, seed, size):
        bits = []
        for name, m in zip(names, matchers):
            k0, k1, conf, wall, rep = timed_match(m, img0, img1)
            err = M.homography_reprojection_error(k0, k1, H)
            r = {"pair": label, "matches": int(len(k0))}
            for t in HOMOGRAPHY_PREC_PX:
                r[f"prec@{t:g}"] = float(np.mean(err < t)) if len(err) else 0.0
            H_est = M.estimate_homography(k0, k1, conf, RANSAC_MAX_MATCHES, HOMOGRAPHY_RANSAC_PX, 0.99999)
            r["corner_err"] = M.homography_corner_error(H_est, H, w, h)
            r["oracle_corner_err"] = M.homography_corner_error(M.oracle_homography(k0, k1, H), H, w, h)
            r["order_corner_errs"] = [M.homography_corner_error(M.estimate_homography(
                k0, k1, conf, RANSAC_MAX_MATCHES, HOMOGRAPHY_RANSAC_PX, 0.99999, order_seed=k), H, w, h)
                for k in range(RANSAC_ORDERS)]
            r["failed"] = H_est is None
            r["wall_ms"] = wall
            r["reported_ms"] = rep
            per[name].append(r)
            bits.append(f"{name} {r['matches']} m, corner {r['corner_err']:.2f} px")
        prog(f"{label}: " + "; ".join(bits))
    methods = {}
    for name in names:
        rows = per[name]
        ce = [r["corner_err"] for r in rows]
        s = {"pairs": len(rows), "matches": _mean([r["matches"] for r in rows])}
        for t in HOMOGRAPHY_PREC_PX:
            s[f"prec@{t:g}"] = _mean([r[f"prec@{t:g}"] for r in rows])
        s.update(M.error_auc(ce, HOMOGRAPHY_AUC_PX))
        s["median_corner_err"] = _median(ce)
        s["median_oracle_corner_err"] = _median([r["oracle_corner_err"] for r in rows])
        by_order = [_median([r["order_corner_errs"][k] for r in rows]) for k in range(RANSAC_ORDERS)]
        s["median_corner_err_orders"] = by_order
        s["median_corner_err_orders_range"] = f"{min(by_order):.2f}-{max(by_order):.2f}"
        s["failures"] = int(sum(r["failed"] for r in rows))
        s["wall_ms"] = _mean([r["wall_ms"] for r in rows])
        s["reported_ms"] = _mean([r["reported_ms"] for r in rows])
        s["corner_errors"] = ce
        s["per_pair"] = rows
        methods[name] = s
    return {
        "set": "homography",
        "params": {"photos": list(photos), "pairs_per_photo": pairs_per_photo, "seed": seed, "size": list(size),
                   "rotation_deg": ROTATION_DEG, "scale_range": SCALE_RANGE, "translation_frac": TRANSLATION_FRAC,
                   "perspective_frac": PERSPECTIVE_FRAC, "gamma_range": GAMMA_RANGE, "gain_range": GAIN_RANGE,
                   "bias_range": BIAS_RANGE, "noise_sigma": NOISE_SIGMA, "ransac_max_matches": RANSAC_MAX_MATCHES,
                   "ransac_px": HOMOGRAPHY_RANSAC_PX, "ransac_conf": 0.99999},
        "methods": methods,
    }


# ----------------------------------------------------------------------------------------------
# 3. Relative pose on a `matchgs datagen` dataset
# ----------------------------------------------------------------------------------------------
POSE_AUC_DEG = (5, 10, 20)
EPI_THR = 5e-4


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Pixel-centre convention: ``fx *= sx, cx = (cx + 0.5) * sx - 0.5`` (same for y)."""
    K = np.array(K, dtype=np.float64)
    K[0, 0] *= sx
    K[1, 1] *= sy
    K[0, 1] *= sx
    K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return K


def load_dataset(dataset_dir: str):
    """``(intrinsics [N,3,3], poses [N,4,4] world->camera, pairs [P,2])`` of a datagen folder."""
    Ks = np.load(os.path.join(dataset_dir, "intrinsics.npy")).astype(np.float64)
    Ts = np.load(os.path.join(dataset_dir, "poses.npy")).astype(np.float64)
    pairs = np.load(os.path.join(dataset_dir, "pairs.npy")).astype(np.int64).reshape(-1, 2)
    return Ks, Ts, pairs


def _select(n: int, max_pairs: Optional[int]) -> np.ndarray:
    if max_pairs is None or max_pairs <= 0 or max_pairs >= n:
        return np.arange(n)
    return np.unique(np.round(np.linspace(0, n - 1, max_pairs)).astype(np.int64))


def eval_dataset(matchers, dataset_dir: str, max_pairs: Optional[int] = 100, size: Tuple[int, int] = (640, 480),
                 verbose: bool = True) -> dict:
    """Relative pose with the LoFTR protocol on a datagen dataset: images gray (``rgb2gray``) and
    resized to ``size`` (W, H, multiples of 32; INTER_AREA when shrinking), K scaled in the
    pixel-centre convention, ``T_0to1 = T1 @ inv(T0)``. ``max_pairs`` pairs evenly spaced over
    ``pairs.npy`` (all when None). Reports AUC@5/10/20 deg, mean matches and the epipolar precision
    (squared symmetric epipolar distance < 5e-4, per-pair mean averaged over pairs); and the AUCs
    for each of :data:`RANSAC_ORDERS` shuffles of the same matches (``auc_orders``, their mean
    ``auc@T_orders_mean``), since OpenCV's RANSAC result depends on the input order."""
    w, h = size
    if w % 32 or h % 32:
        raise ValueError(f"eval_dataset: size {w}x{h} must be a multiple of 32")
    Ks, Ts, pairs = load_dataset(dataset_dir)
    sel = _select(len(pairs), max_pairs)
    cache: Dict[int, Tuple[np.ndarray, np.ndarray]] = {}

    def view(i: int):
        if i not in cache:
            p = os.path.join(dataset_dir, "images", f"{i:06d}.png")
            bgr = cv2.imread(p, cv2.IMREAD_COLOR)
            if bgr is None:
                raise FileNotFoundError(f"eval_dataset: cannot read {p}")
            g = to_gray_u8(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
            H0, W0 = g.shape
            cache[i] = (resize_u8(g, w, h), scale_intrinsics(Ks[i], w / W0, h / H0))
            if len(cache) > 64:
                cache.pop(next(iter(cache)))
        return cache[i]

    names = _unique_names(matchers)
    per = {n: [] for n in names}
    prog = _Progress(f"dataset {os.path.basename(os.path.normpath(dataset_dir))}", len(sel), verbose)
    for p in sel:
        i, j = (int(v) for v in pairs[p])
        img0, K0 = view(i)
        img1, K1 = view(j)
        T = Ts[j] @ np.linalg.inv(Ts[i])
        bits = []
        for name, m in zip(names, matchers):
            k0, k1, conf, wall, rep = timed_match(m, img0, img1)
            r = {"pair": int(p), "i": i, "j": j, "matches": int(len(k0))}
            r.update(M.pose_error(k0, k1, K0, K1, T))
            r["order_errs"] = [M.pose_error(k0, k1, K0, K1, T, order_seed=k)["err"] for k in range(RANSAC_ORDERS)]
            r["epi_prec"] = M.epipolar_precision(k0, k1, T, K0, K1, EPI_THR)
            r["wall_ms"] = wall
            r["reported_ms"] = rep
            per[name].append(r)
            bits.append(f"{name} {r['matches']} m, err {r['err']:.2f} deg")
        prog(f"pair {p} ({i},{j}): " + "; ".join(bits))
    methods = {}
    for name in names:
        rows = per[name]
        errs = [r["err"] for r in rows]
        s = {"pairs": len(rows)}
        s.update(M.error_auc(errs, POSE_AUC_DEG))
        s["matches"] = _mean([r["matches"] for r in rows])
        s["epi_prec"] = _mean([r["epi_prec"] for r in rows])
        s["median_err"] = _median(errs)
        by_order = [M.error_auc([r["order_errs"][k] for r in rows], POSE_AUC_DEG) for k in range(RANSAC_ORDERS)]
        s["auc_orders"] = by_order
        mean = {f"auc@{t}": _mean([a[f"auc@{t}"] for a in by_order]) for t in POSE_AUC_DEG}
        s.update({f"{k}_orders_mean": v for k, v in mean.items()})
        a5 = [a["auc@5"] for a in by_order] if by_order else [float("nan")]
        s["auc_orders_summary"] = ("/".join(f"{100 * mean[f'auc@{t}']:.1f}" for t in POSE_AUC_DEG)
                                   + f" (AUC@5 {100 * min(a5):.1f}-{100 * max(a5):.1f})")
        s["failures"] = int(sum(1 for e in errs if not np.isfinite(e)))
        s["wall_ms"] = _mean([r["wall_ms"] for r in rows])
        s["reported_ms"] = _mean([r["reported_ms"] for r in rows])
        s["per_pair"] = rows
        methods[name] = s
    return {
        "set": f"dataset:{dataset_dir}",
        "params": {"dataset_dir": os.path.abspath(dataset_dir), "size": list(size), "max_pairs": max_pairs,
                   "pairs_total": int(len(pairs)), "pairs_used": [int(v) for v in sel],
                   "ransac": {"thr_px": 0.5, "conf": 0.99999}, "epi_thr": EPI_THR},
        "methods": methods,
    }


# ----------------------------------------------------------------------------------------------
# Everything together
# ----------------------------------------------------------------------------------------------
SetSpec = Union[str, Tuple[str, dict]]


def machine_info() -> dict:
    proc = platform.processor() or ""
    if not proc or proc == platform.machine():
        try:
            with open("/proc/cpuinfo") as f:
                for line in f:
                    if line.lower().startswith("model name"):
                        proc = line.split(":", 1)[1].strip()
                        break
        except OSError:
            pass
    info = {"processor": proc or platform.machine(), "machine": platform.machine(), "cpu_count": os.cpu_count(),
            "platform": platform.platform(), "python": platform.python_version(),
            "opencv": cv2.__version__, "opencv_threads": cv2.getNumThreads(), "numpy": np.__version__}
    if "torch" in sys.modules:
        torch = sys.modules["torch"]
        info["torch"] = torch.__version__
        info["torch_threads"] = torch.get_num_threads()
    return info


def evaluate_all(matchers, sets: Sequence[SetSpec] = ("motorcycle", "homography"), verbose: bool = True) -> dict:
    """Runs each set on all matchers. ``sets`` items: ``"motorcycle"``, ``"homography"``,
    ``"dataset:DIR"``, or ``(name, kwargs)`` with the keyword arguments of the protocol function
    (e.g. ``("homography", {"pairs_per_photo": 3})``, ``("dataset:/data/ds", {"max_pairs": 50})``).
    Returns ``{"meta": {...}, "methods": [names], "sets": {key: result}}`` (plain Python types,
    floats may be inf/nan: see :func:`json_safe`)."""
    matchers = list(matchers)
    out = {"meta": {"date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                    "machine": machine_info()},
           "methods": _unique_names(matchers), "sets": {}}
    for spec in sets:
        name, kw = (spec, {}) if isinstance(spec, str) else (spec[0], dict(spec[1]))
        if name == "motorcycle":
            res = eval_motorcycle(matchers, verbose=verbose, **kw)
        elif name == "homography":
            res = eval_homography(matchers, verbose=verbose, **kw)
        elif name.startswith("dataset:"):
            res = eval_dataset(matchers, name.split(":", 1)[1], verbose=verbose, **kw)
        else:
            raise ValueError(f"unknown set {name!r} (motorcycle, homography, dataset:DIR)")
        key = name
        while key in out["sets"]:
            key += "'"
        out["sets"][key] = res
    return out


def json_safe(obj):
    """numpy -> Python; non-finite floats -> None (inf = failure, nan = undefined, see EVAL.md)."""
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist())
    if isinstance(obj, (np.bool_, bool)):
        return bool(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        v = float(obj)
        return v if math.isfinite(v) else None
    return obj


def _fmt(v, kind: str) -> str:
    if v is None:
        return "-"
    if isinstance(v, float) and math.isnan(v):
        return "-"
    if isinstance(v, float) and math.isinf(v):
        return "inf"
    if kind == "int":
        return f"{int(round(v))}"
    if kind == "f1":
        return f"{v:.1f}"
    if kind == "f2":
        return f"{v:.2f}"
    if kind == "f3":
        return f"{v:.3f}"
    if kind == "pct":
        return f"{100 * v:.1f}"
    return str(v)


_COLUMNS = {
    "motorcycle": [("matches", "matches", "int"), ("valid GT", "valid", "int"), ("PCK@1", "pck@1", "f3"),
                   ("PCK@3", "pck@3", "f3"), ("PCK@5", "pck@5", "f3"), ("correct@3", "correct@3", "int"),
                   ("median EPE px", "median_epe", "f2"), ("R err deg", "R_err", "f2"), ("t err deg", "t_err", "f2"),
                   ("pose err deg", "err", "f2"), ("pose inliers", "inliers", "int"), ("ms", "wall_ms", "f1"),
                   ("reported ms", "reported_ms", "f1")],
    "homography": [("pairs", "pairs", "int"), ("matches/pair", "matches", "f1"), ("prec@1", "prec@1", "f3"),
                   ("prec@3", "prec@3", "f3"), ("prec@5", "prec@5", "f3"), ("AUC@3", "auc@3", "pct"),
                   ("AUC@5", "auc@5", "pct"), ("AUC@10", "auc@10", "pct"), ("median corner err px", "median_corner_err", "f2"),
                   (f"median, {RANSAC_ORDERS} RANSAC input orders", "median_corner_err_orders_range", "str"),
                   ("LS on GT inliers px", "median_oracle_corner_err", "f2"), ("failures", "failures", "int"), ("ms/pair", "wall_ms", "f1"), ("reported ms", "reported_ms", "f1")],
    "dataset": [("pairs", "pairs", "int"), ("AUC@5", "auc@5", "pct"), ("AUC@10", "auc@10", "pct"),
                ("AUC@20", "auc@20", "pct"),
                (f"AUC@5/10/20, mean of {RANSAC_ORDERS} RANSAC input orders", "auc_orders_summary", "str"),
                ("matches/pair", "matches", "f1"), ("epi prec", "epi_prec", "f3"),
                ("median err deg", "median_err", "f2"), ("failures", "failures", "int"), ("ms/pair", "wall_ms", "f1"),
                ("reported ms", "reported_ms", "f1")],
}


def to_markdown(report: dict) -> str:
    """One table per set (one row per method), the machine and the date. AUCs are in percent."""
    meta = report.get("meta", {})
    mach = meta.get("machine", {})
    lines = ["# MatchGS evaluation", "",
             f"- date: {meta.get('date', '?')}",
             f"- machine: {mach.get('processor', '?')}, {mach.get('cpu_count', '?')} CPUs ({mach.get('platform', '')})"]
    if "torch_threads" in mach:
        lines.append(f"- torch {mach.get('torch')} with {mach['torch_threads']} threads, OpenCV {mach.get('opencv')}")
    for key, res in report.get("sets", {}).items():
        kind = "dataset" if key.startswith("dataset") else key.rstrip("'")
        cols = _COLUMNS[kind]
        lines += ["", f"## {key}", ""]
        p = res.get("params", {})
        if kind == "homography":
            lines.append(f"{len(p.get('photos', []))} photos x {p.get('pairs_per_photo')} pairs, seed {p.get('seed')}, "
                         f"{p.get('size')}; RANSAC 3 px on the top {p.get('ransac_max_matches')} matches; AUC in %.")
        elif kind == "motorcycle":
            lines.append(f"Middlebury Motorcycle at {p.get('size')} (scored at {p.get('original_size')}); "
                         "PCK over matches with valid GT; pose: LoFTR RANSAC 0.5 px vs R=I, t=-x.")
        else:
            lines.append(f"{p.get('dataset_dir')}: {len(p.get('pairs_used', []))} of {p.get('pairs_total')} pairs at "
                         f"{p.get('size')}; LoFTR RANSAC 0.5 px; AUC in %; epi prec: sq. sym. epipolar dist < 5e-4.")
        lines += ["", "| method | " + " | ".join(c[0] for c in cols) + " |",
                  "|---|" + "---|" * len(cols)]
        for name, r in res.get("methods", {}).items():
            lines.append(f"| {name} | " + " | ".join(_fmt(r.get(c[1]), c[2]) for c in cols) + " |")
        if kind == "homography":
            lines += ["", "Per-pair corner errors (px):", ""]
            for name, r in res.get("methods", {}).items():
                ce = ", ".join(_fmt(v, "f2") for v in r.get("corner_errors", []))
                lines.append(f"- {name}: {ce}")
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------------------------
# CLI
# ----------------------------------------------------------------------------------------------
def _parse_size(s: str) -> Tuple[int, int]:
    try:
        w, h = (int(v) for v in s.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size {s!r}: expected WxH, e.g. 640x480")
    return w, h


def _build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m matchgs_train.evaluate",
        description="Evaluate matchers on the offline protocols (python/matchgs_train/EVAL.md).")
    ap.add_argument("--sift", action="store_true", help="OpenCV SIFT + ratio test 0.8")
    ap.add_argument("--torch", action="append", default=[], metavar="CKPT",
                    help="a matchgs_train checkpoint (matchgs_train.arch.load_for_inference); repeatable")
    ap.add_argument("--torch-offset", type=float, default=None,
                    help="override the torch model's output frame (default: its own, 3.5 for matchgs_train "
                         "checkpoints, 0 otherwise)")
    ap.add_argument("--torch-ref", action="append", default=[], metavar="VARIANT",
                    help="development: a random matchgs_ref.build_model(VARIANT) model (results meaningless)")
    ap.add_argument("--mgw", action="append", default=[], metavar="FILE", help="a .mgw file run by the Rust CLI; repeatable")
    ap.add_argument("--binary", default="target/release/matchgs", help="the matchgs binary (relative: cwd, then repo root)")
    ap.add_argument("--threads", type=int, default=None,
                    help="threads for torch, OpenCV and the Rust CLI (default: each library's own default)")
    ap.add_argument("--threshold", type=float, default=None,
                    help="coarse threshold for the torch and Rust matchers (default: the model's)")
    ap.add_argument("--sets", default="motorcycle,homography",
                    help="comma-separated: motorcycle, homography, dataset:DIR (default motorcycle,homography)")
    ap.add_argument("--photos", default=",".join(HOMOGRAPHY_PHOTOS), help="homography: skimage.data photo names")
    ap.add_argument("--pairs-per-photo", type=int, default=10, help="homography: pairs per photo (default 10)")
    ap.add_argument("--seed", type=int, default=HOMOGRAPHY_SEED, help=f"homography seed (default {HOMOGRAPHY_SEED})")
    ap.add_argument("--max-pairs", type=int, default=100, help="dataset: at most this many pairs, evenly spaced (0 = all)")
    ap.add_argument("--size", type=_parse_size, default=(640, 480), help="dataset: network size WxH (default 640x480)")
    ap.add_argument("--out", default=None, help="JSON report (everything, per-pair numbers included)")
    ap.add_argument("--markdown", default=None, help="markdown report (one table per set)")
    ap.add_argument("--quiet", action="store_true", help="no per-pair progress lines")
    return ap


def build_matchers(args) -> list:
    matchers = []
    if args.sift:
        matchers.append(SiftMatcher())
    if args.torch or args.torch_ref:
        import torch

        if args.threads:
            torch.set_num_threads(args.threads)
        if _PY_DIR not in sys.path:
            sys.path.insert(0, _PY_DIR)
        for ck in args.torch:
            from matchgs_train.arch import load_for_inference  # lazy: the trainer's module

            model = load_for_inference(ck)
            matchers.append(TorchMatcher(model, offset=args.torch_offset, threshold=args.threshold,
                                         name=f"torch:{os.path.basename(ck)}"))
        for v in args.torch_ref:
            from .reference import build_model

            matchers.append(TorchMatcher(build_model(v), offset=args.torch_offset,
                                         threshold=args.threshold, name=f"torch-ref:{v}"))
    for w in args.mgw:
        matchers.append(MgwMatcher(w, binary=args.binary, threads=args.threads, threshold=args.threshold))
    return matchers


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = _build_parser().parse_args(argv)
    if args.threads:
        cv2.setNumThreads(args.threads)
    try:
        matchers = build_matchers(args)
    except (FileNotFoundError, ImportError) as e:
        print(f"evaluate: error: {e}", file=sys.stderr)
        return 1
    if not matchers:
        print("evaluate: error: no matcher given (--sift, --torch CKPT, --mgw FILE)", file=sys.stderr)
        return 2
    sets: List[SetSpec] = []
    for s in (v.strip() for v in args.sets.split(",")):
        if not s:
            continue
        if s == "homography":
            sets.append((s, {"photos": tuple(p for p in args.photos.split(",") if p),
                             "pairs_per_photo": args.pairs_per_photo, "seed": args.seed}))
        elif s.startswith("dataset:"):
            sets.append((s, {"max_pairs": args.max_pairs or None, "size": args.size}))
        elif s == "motorcycle":
            sets.append(s)
        else:
            print(f"evaluate: error: unknown set {s!r} (motorcycle, homography, dataset:DIR)", file=sys.stderr)
            return 2
    report = evaluate_all(matchers, sets, verbose=not args.quiet)
    report["meta"]["argv"] = list(sys.argv if argv is None else argv)
    md = to_markdown(report)
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w") as f:
            json.dump(json_safe(report), f, indent=1, allow_nan=False)
    if args.markdown:
        os.makedirs(os.path.dirname(os.path.abspath(args.markdown)), exist_ok=True)
        with open(args.markdown, "w") as f:
            f.write(md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
