"""Protocol 1: Middlebury 2014 Motorcycle (scikit-image): GT disparity PCK/EPE and the relative
pose error against the calibrated rig (EVAL.md)."""
from __future__ import annotations

from typing import Sequence, Tuple

import numpy as np

from .. import metrics as M
from ..matchers import fpn_work, timed_match
from .common import Progress, resize_u8, to_gray_u8, to_original, unique_names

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
    names = unique_names(matchers)
    prog = Progress("motorcycle", len(matchers), verbose)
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
        r["fine_fpn_work"] = fpn_work(m)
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
