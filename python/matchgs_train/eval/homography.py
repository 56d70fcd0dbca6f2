"""Protocol 2: HPatches-style synthetic homographies of held-out scikit-image photographs:
corner-error AUC@3/5/10 px (EVAL.md). The pairs are seeded per photo and index, so the export's
parity pictures and the trainer reuse them."""
from __future__ import annotations

import math
import zlib
from typing import Sequence, Tuple, Union

import cv2
import numpy as np

from .. import metrics as M
from ..matchers import fpn_work, timed_match
from .common import RANSAC_ORDERS, Progress, mean_skip_none, median_skip_none, resize_u8, to_gray_u8, unique_names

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
    names = unique_names(matchers)
    per = {n: [] for n in names}
    w, h = size
    total = len(photos) * pairs_per_photo
    prog = Progress("homography", total, verbose)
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
            r["fine_fpn_work"] = fpn_work(m)
            per[name].append(r)
            bits.append(f"{name} {r['matches']} m, corner {r['corner_err']:.2f} px")
        prog(f"{label}: " + "; ".join(bits))
    methods = {}
    for name in names:
        rows = per[name]
        ce = [r["corner_err"] for r in rows]
        s = {"pairs": len(rows), "matches": mean_skip_none([r["matches"] for r in rows])}
        for t in HOMOGRAPHY_PREC_PX:
            s[f"prec@{t:g}"] = mean_skip_none([r[f"prec@{t:g}"] for r in rows])
        s.update(M.error_auc(ce, HOMOGRAPHY_AUC_PX))
        s["median_corner_err"] = median_skip_none(ce)
        s["median_oracle_corner_err"] = median_skip_none([r["oracle_corner_err"] for r in rows])
        by_order = [median_skip_none([r["order_corner_errs"][k] for r in rows]) for k in range(RANSAC_ORDERS)]
        s["median_corner_err_orders"] = by_order
        s["median_corner_err_orders_range"] = f"{min(by_order):.2f}-{max(by_order):.2f}"
        s["failures"] = int(sum(r["failed"] for r in rows))
        s["wall_ms"] = mean_skip_none([r["wall_ms"] for r in rows])
        s["reported_ms"] = mean_skip_none([r["reported_ms"] for r in rows])
        s["fine_fpn_work"] = median_skip_none([r["fine_fpn_work"] for r in rows])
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
