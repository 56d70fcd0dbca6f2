"""Geometric evaluation metrics (numpy + OpenCV), following the LoFTR / EfficientLoFTR protocols.

Conventions used throughout:

* Keypoints are float arrays ``[N, 2]`` of ``(x, y)`` in the **pixel-index frame**: pixel
  ``(row i, col j)`` is at ``(x, y) = (j, i)``; OpenCV's warp functions use the same frame.
* Intrinsics ``K`` are 3x3 in the same frame (``cx`` is the x of the principal point as a pixel
  index). ``T_0to1`` is a 4x4 rigid transform taking camera-0 coordinates to camera-1 coordinates.
* A failed estimate has error ``inf``; failures stay in every AUC denominator.

See python/matchgs_train/EVAL.md for the protocols that use these functions.
"""
from __future__ import annotations

from typing import Dict, Iterable, Optional, Sequence, Tuple

import cv2
import numpy as np

__all__ = [
    "error_auc",
    "estimate_pose",
    "relative_pose_error",
    "pose_error",
    "essential_from_pose",
    "symmetric_epipolar_distance",
    "epipolar_precision",
    "homography_corner_error",
    "homography_reprojection_error",
    "estimate_homography",
    "stereo_errors",
    "stereo_correct",
]

_trapezoid = getattr(np, "trapezoid", None) or getattr(np, "trapz")


# ----------------------------------------------------------------------------------------------
# AUC
# ----------------------------------------------------------------------------------------------
def error_auc(errors: Iterable[float], thresholds: Sequence[float]) -> Dict[str, float]:
    """Area under the recall-vs-error curve up to each threshold, normalised by the threshold
    (LoFTR ``error_auc`` = SuperGlue ``pose_auc``).

    The errors are sorted and 0 is prepended; recall is ``linspace(0, 1, N + 1)``; for each
    threshold T: ``k = searchsorted(errors, T)``, ``x = errors[:k] + [T]``,
    ``y = recall[:k] + [recall[k - 1]]``, ``AUC = trapz(y, x) / T``. Failures (``inf``, and
    ``nan``, which is treated as ``inf``) count in N but never reach any threshold.

    Returns ``{"auc@T": value}`` with T formatted by ``%g`` (e.g. ``"auc@5"``). An empty input
    gives 0 for every threshold.
    """
    e = np.asarray(list(errors), dtype=np.float64).ravel()
    e = np.where(np.isnan(e), np.inf, e)
    out: Dict[str, float] = {}
    if e.size == 0:
        return {f"auc@{t:g}": 0.0 for t in thresholds}
    e = np.concatenate([[0.0], np.sort(e)])
    recall = np.linspace(0.0, 1.0, e.size)
    for t in thresholds:
        k = int(np.searchsorted(e, t))
        x = np.concatenate([e[:k], [t]])
        y = np.concatenate([recall[:k], [recall[k - 1]]])
        out[f"auc@{t:g}"] = float(_trapezoid(y, x) / t)
    return out


# ----------------------------------------------------------------------------------------------
# Relative pose (LoFTR src/utils/metrics.py)
# ----------------------------------------------------------------------------------------------
def _as_points(k) -> np.ndarray:
    k = np.asarray(k, dtype=np.float64)
    return k.reshape(-1, 2)


def _normalise(k: np.ndarray, K: np.ndarray) -> np.ndarray:
    K = np.asarray(K, dtype=np.float64)
    return (k - K[[0, 1], [2, 2]][None]) / K[[0, 1], [0, 1]][None]


def estimate_pose(k0, k1, K0, K1, thr_px: float = 0.5, conf: float = 0.99999,
                  distance_thresh: Optional[float] = None, order_seed: Optional[int] = None
                  ) -> Optional[Tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Relative pose from matches with the LoFTR protocol. Returns ``(R, t, inlier_mask)`` or
    ``None`` (failure: fewer than 5 matches, or no essential matrix).

    * keypoints normalised ``(x - c) / f`` with K0 and K1 separately;
    * RANSAC threshold ``thr_px / mean([K0.fx, K1.fy, K0.fx, K1.fy])`` (sic, as upstream);
    * ``cv2.findEssentialMat(k0n, k1n, I3, threshold=thr, prob=conf, method=cv2.RANSAC)``
      (OpenCV's default maxIters; upstream's RANSAC_MAX_ITERS is not passed);
    * for every stacked 3x3 solution, ``cv2.recoverPose(E, k0n, k1n, I3, 1e9, mask=mask)``
      exactly as upstream calls it; the solution with the most cheirality inliers is kept
      (strictly more than the previous best, starting from 0).

    Note on that recoverPose call: with five positional arguments the OpenCV Python binding
    resolves to the ``recoverPose(E, p1, p2, cameraMatrix[, R[, t[, mask]]])`` overload (the
    ``1e9`` is taken as the R output buffer), so OpenCV's internal distance threshold of 50
    (in units of the unit-length baseline) applies, not 1e9. This is what the upstream code
    actually does (it unpacks four return values); we reproduce the call, not its intent. A
    consequence: when every triangulated point is farther than 50 baselines (a near-pure
    rotation), no solution has a cheirality inlier and the pair fails. ``distance_thresh=X``
    (not the protocol) calls the ``distanceThresh`` overload explicitly instead.
    As upstream, the same RANSAC ``mask`` array is passed to every recoverPose call, which
    narrows it in place to the cheirality inliers of each solution tried.
    ``t`` is returned as a unit vector of shape [3]; ``inlier_mask`` (bool [N]) is the mask as it
    was right after the kept solution's recoverPose (RANSAC and cheirality inliers).
    An OpenCV exception (degenerate input, e.g. the ``solvePoly`` assertion on near-duplicate
    points) also counts as a failure (upstream would crash instead).
    ``order_seed``: the matches are shuffled first (``default_rng(order_seed).permutation``; the
    mask comes back in the caller's order), to see how much the result owes to the input order, as
    :func:`estimate_homography`'s.
    """
    k0 = _as_points(k0)
    k1 = _as_points(k1)
    if len(k0) < 5:
        return None
    if order_seed is not None:
        order = np.random.default_rng(order_seed).permutation(len(k0))
        ret = estimate_pose(k0[order], k1[order], K0, K1, thr_px, conf, distance_thresh)
        if ret is None:
            return None
        mask = np.empty_like(ret[2])
        mask[order] = ret[2]
        return ret[0], ret[1], mask
    K0 = np.asarray(K0, dtype=np.float64)
    K1 = np.asarray(K1, dtype=np.float64)
    k0n = _normalise(k0, K0)
    k1n = _normalise(k1, K1)
    thr = thr_px / np.mean([K0[0, 0], K1[1, 1], K0[0, 0], K1[1, 1]])
    try:
        E, mask = cv2.findEssentialMat(k0n, k1n, np.eye(3), threshold=thr, prob=conf, method=cv2.RANSAC)
    except cv2.error:  # degenerate samples can trip OpenCV's solvePoly assertion: a failure
        return None
    if E is None:
        return None
    best = 0
    ret = None
    for E_i in np.split(E, len(E) // 3):
        try:
            if distance_thresh is None:  # the upstream call, verbatim
                r = cv2.recoverPose(E_i, k0n, k1n, np.eye(3), 1e9, mask=mask)
            else:
                r = cv2.recoverPose(E_i, k0n, k1n, np.eye(3), distanceThresh=float(distance_thresh),
                                    mask=mask)
        except cv2.error:
            continue
        n, R, t = r[0], r[1], r[2]
        if n > best:
            ret = (R, t[:, 0], mask.ravel() > 0)
            best = n
    return ret


def relative_pose_error(T_0to1, R, t, ignore_gt_t_thr: float = 0.0) -> Tuple[float, float]:
    """``(t_err, R_err)`` in degrees (LoFTR order and definitions).

    ``t_err`` = angle between ``t`` and the GT translation, folded as ``min(a, 180 - a)`` (E's
    sign ambiguity); set to 0 when ``|t_gt| < ignore_gt_t_thr`` (0 by default, as upstream).
    ``R_err = arccos(clip((tr(R^T R_gt) - 1) / 2, -1, 1))``. The pair's pose error is
    ``max(R_err, t_err)`` (see :func:`pose_error`).
    """
    T_0to1 = np.asarray(T_0to1, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64).ravel()
    t_gt = T_0to1[:3, 3]
    n = np.linalg.norm(t_gt) * np.linalg.norm(t)
    t_err = float(np.rad2deg(np.arccos(np.clip(np.dot(t_gt, t) / n, -1.0, 1.0))))
    t_err = min(t_err, 180.0 - t_err)
    if np.linalg.norm(t_gt) < ignore_gt_t_thr:
        t_err = 0.0
    R_gt = T_0to1[:3, :3]
    cos = (np.trace(np.asarray(R, dtype=np.float64).T @ R_gt) - 1.0) / 2.0
    R_err = float(np.rad2deg(np.abs(np.arccos(np.clip(cos, -1.0, 1.0)))))
    return t_err, R_err


def pose_error(k0, k1, K0, K1, T_0to1, thr_px: float = 0.5, conf: float = 0.99999,
               order_seed: Optional[int] = None) -> Dict[str, float]:
    """:func:`estimate_pose` + :func:`relative_pose_error` for one pair. Returns
    ``{"R_err", "t_err", "err" (= max of the two), "inliers"}``; a failure gives ``inf`` errors
    and 0 inliers."""
    ret = estimate_pose(k0, k1, K0, K1, thr_px=thr_px, conf=conf, order_seed=order_seed)
    if ret is None:
        return {"R_err": float("inf"), "t_err": float("inf"), "err": float("inf"), "inliers": 0}
    R, t, mask = ret
    t_err, R_err = relative_pose_error(T_0to1, R, t)
    return {"R_err": R_err, "t_err": t_err, "err": max(R_err, t_err), "inliers": int(mask.sum())}


# ----------------------------------------------------------------------------------------------
# Epipolar precision
# ----------------------------------------------------------------------------------------------
def _skew(v: np.ndarray) -> np.ndarray:
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def essential_from_pose(T_0to1) -> np.ndarray:
    """GT essential matrix ``E = [t]x R`` from the raw GT t (as upstream; the symmetric epipolar
    distance below is invariant to the scale of E, so t need not be normalised)."""
    T = np.asarray(T_0to1, dtype=np.float64)
    return _skew(T[:3, 3]) @ T[:3, :3]


def symmetric_epipolar_distance(k0, k1, T_0to1, K0, K1) -> np.ndarray:
    """Squared symmetric epipolar distance in normalised coordinates (LoFTR
    ``symmetric_epipolar_distance``): with x0, x1 homogeneous K-normalised points and
    ``E = [t]x R``: ``d = (x1^T E x0)^2 * (1 / ((E x0)_1^2 + (E x0)_2^2) + 1 / ((E^T x1)_1^2 + (E^T x1)_2^2))``.
    """
    k0 = _as_points(k0)
    k1 = _as_points(k1)
    E = essential_from_pose(T_0to1)
    p0 = np.concatenate([_normalise(k0, K0), np.ones((len(k0), 1))], 1)
    p1 = np.concatenate([_normalise(k1, K1), np.ones((len(k1), 1))], 1)
    Ep0 = p0 @ E.T
    p1Ep0 = np.sum(p1 * Ep0, -1)
    Etp1 = p1 @ E
    with np.errstate(divide="ignore", invalid="ignore"):
        d = p1Ep0 ** 2 * (1.0 / (Ep0[:, 0] ** 2 + Ep0[:, 1] ** 2) + 1.0 / (Etp1[:, 0] ** 2 + Etp1[:, 1] ** 2))
    return d


def epipolar_distance_px(k0, k1, T_0to1, K0, K1) -> np.ndarray:
    """Mean of the two point-to-epipolar-line distances in pixels: with ``F = K1^-T E K0^-1``,
    ``(|x1^T F x0| / |(F x0)_12| + |x1^T F x0| / |(F^T x1)_12|) / 2`` for pixel points x0, x1 (the
    precision of correct matches, where the pose protocol's 0.5 px RANSAC threshold bites)."""
    k0 = _as_points(k0)
    k1 = _as_points(k1)
    E = essential_from_pose(T_0to1)
    F = np.linalg.inv(np.asarray(K1, np.float64)).T @ E @ np.linalg.inv(np.asarray(K0, np.float64))
    p0 = np.concatenate([k0, np.ones((len(k0), 1))], 1)
    p1 = np.concatenate([k1, np.ones((len(k1), 1))], 1)
    Fp0 = p0 @ F.T
    Ftp1 = p1 @ F
    r = np.abs(np.sum(p1 * Fp0, -1))
    with np.errstate(divide="ignore", invalid="ignore"):
        return 0.5 * (r / np.hypot(Fp0[:, 0], Fp0[:, 1]) + r / np.hypot(Ftp1[:, 0], Ftp1[:, 1]))


def epipolar_precision(k0, k1, T_0to1, K0, K1, thr: float = 5e-4) -> float:
    """Fraction of matches with squared symmetric epipolar distance ``< thr`` (5e-4: LoFTR's
    ScanNet ``EPI_ERR_THR``); 0 matches give 0 (as upstream ``epidist_prec``)."""
    d = symmetric_epipolar_distance(k0, k1, T_0to1, K0, K1)
    if d.size == 0:
        return 0.0
    return float(np.mean(d < thr))


# ----------------------------------------------------------------------------------------------
# Homography
# ----------------------------------------------------------------------------------------------
def _apply_h(H: np.ndarray, pts: np.ndarray) -> np.ndarray:
    p = np.concatenate([pts, np.ones((len(pts), 1))], 1) @ np.asarray(H, dtype=np.float64).T
    return p[:, :2] / p[:, 2:3]


def homography_corner_error(H_est, H_gt, w: int, h: int) -> float:
    """Mean L2 distance between the image-0 corners ``(0,0), (w-1,0), (0,h-1), (w-1,h-1)`` warped
    by ``H_est`` and by ``H_gt`` (both map image-0 pixels to image-1 pixels). ``H_est is None``
    (no estimate) gives ``inf``."""
    if H_est is None:
        return float("inf")
    corners = np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1]], dtype=np.float64)
    err = np.linalg.norm(_apply_h(H_est, corners) - _apply_h(H_gt, corners), axis=1)
    v = float(np.mean(err))
    return v if np.isfinite(v) else float("inf")


def homography_reprojection_error(k0, k1, H_gt) -> np.ndarray:
    """``||H_gt k0 - k1||`` per match (pixels of image 1)."""
    k0 = _as_points(k0)
    k1 = _as_points(k1)
    if len(k0) == 0:
        return np.zeros(0)
    return np.linalg.norm(_apply_h(H_gt, k0) - k1, axis=1)


def estimate_homography(k0, k1, conf=None, max_matches: int = 1000, thr_px: float = 3.0,
                        confidence: float = 0.99999, order_seed: Optional[int] = None) -> Optional[np.ndarray]:
    """The HPatches protocol solver: keep at most the ``max_matches`` most confident matches
    (stable sort by descending ``conf``; all matches, in order, when ``conf`` is None), then
    ``cv2.findHomography(k0, k1, cv2.RANSAC, thr_px, confidence=confidence)``. Fewer than 4
    matches, or no solution, gives None. ``order_seed``: the kept matches are shuffled first
    (``default_rng(order_seed).permutation``); OpenCV's RANSAC samples with a fixed seed, so this
    is how to see how much its result owes to the input order (``EVAL.md``)."""
    k0 = _as_points(k0)
    k1 = _as_points(k1)
    if conf is not None and len(k0) > max_matches:
        order = np.argsort(-np.asarray(conf, dtype=np.float64), kind="stable")[:max_matches]
        k0, k1 = k0[order], k1[order]
    elif len(k0) > max_matches:
        k0, k1 = k0[:max_matches], k1[:max_matches]
    if len(k0) < 4:
        return None
    if order_seed is not None:
        order = np.random.default_rng(order_seed).permutation(len(k0))
        k0, k1 = k0[order], k1[order]
    H, _ = cv2.findHomography(k0, k1, cv2.RANSAC, thr_px, confidence=confidence)
    return _solution(H)


def _solution(H) -> Optional[np.ndarray]:
    """``cv2.findHomography``'s result, or None where it found none (or a non-finite one)."""
    return H if H is not None and H.shape == (3, 3) and np.all(np.isfinite(H)) else None


def oracle_homography(k0, k1, H_gt, thr_px: float = 3.0) -> Optional[np.ndarray]:
    """A diagnostic, not the protocol: the least-squares homography (``cv2.findHomography``
    method 0) of the matches the *ground truth* calls inliers (``||H_gt k0 - k1|| < thr_px``), all
    of them. Its corner error is what the matches' geometry allows when no inlier has to be
    guessed; the gap to :func:`estimate_homography`'s is what RANSAC loses to their pixel noise
    (``EVAL.md``). Fewer than 4 such matches gives None."""
    k0 = _as_points(k0)
    k1 = _as_points(k1)
    keep = homography_reprojection_error(k0, k1, H_gt) < thr_px
    if keep.sum() < 4:
        return None
    return _solution(cv2.findHomography(k0[keep], k1[keep], 0)[0])


# ----------------------------------------------------------------------------------------------
# Rectified stereo
# ----------------------------------------------------------------------------------------------
def _sample_disparity(k0: np.ndarray, disp: np.ndarray) -> np.ndarray:
    """Disparity at the rounded left pixel (``floor(v + 0.5)``, half up); nan outside the image
    or where the map is not finite or not > 0."""
    disp = np.asarray(disp)
    if disp.ndim == 3:  # tolerate an [H, W, C] map (skimage's docstring mentions one)
        disp = disp[..., 0]
    h, w = disp.shape
    d = np.full(len(k0), np.nan)
    if len(k0) == 0:
        return d
    with np.errstate(invalid="ignore"):
        col = np.floor(k0[:, 0] + 0.5)
        row = np.floor(k0[:, 1] + 0.5)
    inside = np.isfinite(col) & np.isfinite(row) & (col >= 0) & (col < w) & (row >= 0) & (row < h)
    v = disp[row[inside].astype(np.int64), col[inside].astype(np.int64)].astype(np.float64)
    v = np.where(np.isfinite(v) & (v > 0), v, np.nan)
    d[inside] = v
    return d


def stereo_errors(k0, k1, disp) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For a rectified pair with a left-image disparity map (``x_R = x_L - d(x_L, y_L)``, same
    row): returns ``(valid, dx, dy)`` with ``valid`` (bool [N]) where the disparity at the
    rounded left pixel is finite and > 0, ``dx = x1 - (x0 - d)``, ``dy = y1 - y0`` (nan where
    not valid). Keypoints and ``disp`` must be in the same (original) frame."""
    k0 = _as_points(k0)
    k1 = _as_points(k1)
    d = _sample_disparity(k0, disp)
    valid = np.isfinite(d)
    dx = k1[:, 0] - (k0[:, 0] - d)
    dy = np.where(valid, k1[:, 1] - k0[:, 1], np.nan)
    return valid, dx, dy


def stereo_correct(k0, k1, disp, thr: float) -> Tuple[np.ndarray, np.ndarray]:
    """``(valid, correct)``, bool [N] each: ``valid`` as in :func:`stereo_errors`; ``correct``
    (a subset of valid) where ``|x1 - (x0 - d)| < thr`` and ``|y1 - y0| < thr``."""
    valid, dx, dy = stereo_errors(k0, k1, disp)
    with np.errstate(invalid="ignore"):
        correct = valid & (np.abs(dx) < thr) & (np.abs(dy) < thr)
    return valid, correct
