"""Protocol 3: relative pose AUC@5/10/20 (LoFTR protocol) on a ``matchgs datagen`` dataset folder
or a Strecha scene with ground-truth cameras (EVAL.md)."""
from __future__ import annotations

import os
from typing import Dict, Optional, Sequence, Tuple

import cv2
import numpy as np

from .. import metrics as M
from ..matchers import fpn_work, timed_match
from .common import RANSAC_ORDERS, Progress, mean_skip_none, median_skip_none, resize_u8, to_gray_u8, unique_names

POSE_AUC_DEG = (5, 10, 20)
EPI_THR = 5e-4
# Pixel epipolar-distance thresholds of the per-pair precision columns (fine accuracy).
EPI_PX = (0.5, 1.0)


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
    Ks, Ts, pairs = load_dataset(dataset_dir)
    sel = _select(len(pairs), max_pairs)
    paths = [os.path.join(dataset_dir, "images", f"{i:06d}.png") for i in range(len(Ks))]
    label = f"dataset {os.path.basename(os.path.normpath(dataset_dir))}"
    methods = _eval_pose_pairs(matchers, paths, Ks, Ts, [tuple(int(v) for v in pairs[p]) for p in sel],
                               [int(p) for p in sel], size, label, verbose)
    return {
        "set": f"dataset:{dataset_dir}",
        "params": {"dataset_dir": os.path.abspath(dataset_dir), "size": list(size), "max_pairs": max_pairs,
                   "pairs_total": int(len(pairs)), "pairs_used": [int(v) for v in sel],
                   "ransac": {"thr_px": 0.5, "conf": 0.99999}, "epi_thr": EPI_THR},
        "methods": methods,
    }


STRECHA_GAPS = (1, 2, 3)
STRECHA_SIZE = (640, 416)


def load_strecha(scene_dir: str):
    """``(image paths, intrinsics [N,3,3], poses [N,4,4] world->camera)`` of a Strecha scene folder
    (``NNNN.jpg`` and ``NNNN.jpg.camera``: K, distortion, camera-to-world R, centre C, size; the
    projection is ``x ~ K R^T (X - C)``, so world->camera is ``[R^T | -R^T C]``)."""
    names = sorted(f for f in os.listdir(scene_dir) if f.endswith(".jpg") and os.path.exists(
        os.path.join(scene_dir, f + ".camera")))
    if not names:
        raise FileNotFoundError(f"load_strecha: no NNNN.jpg with NNNN.jpg.camera in {scene_dir}")
    Ks, Ts = [], []
    for n in names:
        cam = os.path.join(scene_dir, n + ".camera")
        with open(cam) as f:
            rows = [[float(v) for v in line.split()] for line in f if line.strip()]
        if len(rows) < 8 or any(len(r) != 3 for r in rows[:3] + rows[4:8]):
            raise ValueError(f"load_strecha: {cam}: expected K (3 rows), distortion, R (3 rows), C")
        K, R, C = np.array(rows[0:3]), np.array(rows[4:7]), np.array(rows[7])
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R.T, -R.T @ C
        Ks.append(K)
        Ts.append(T)
    return [os.path.join(scene_dir, n) for n in names], np.stack(Ks), np.stack(Ts)


def eval_strecha(matchers, scene_dir: str, size: Tuple[int, int] = STRECHA_SIZE,
                 gaps: Sequence[int] = STRECHA_GAPS, verbose: bool = True) -> dict:
    """The Strecha development protocol (EVAL.md, ``strecha:SCENE_DIR``): pairs ``(i, i + g)``
    for every gap ``g`` of ``gaps``, images resized to ``size`` with K scaled, then the LoFTR pose
    protocol of :func:`eval_dataset` (every pair; the same report)."""
    paths, Ks, Ts = load_strecha(scene_dir)
    pairs = [(i, i + g) for i in range(len(paths)) for g in gaps if i + g < len(paths)]
    label = f"strecha {os.path.basename(os.path.normpath(scene_dir))}"
    methods = _eval_pose_pairs(matchers, paths, Ks, Ts, pairs, list(range(len(pairs))), size, label, verbose)
    return {
        "set": f"strecha:{scene_dir}",
        "params": {"dataset_dir": os.path.abspath(scene_dir), "size": list(size), "gaps": list(gaps),
                   "pairs_total": len(pairs), "pairs_used": list(range(len(pairs))),
                   "ransac": {"thr_px": 0.5, "conf": 0.99999}, "epi_thr": EPI_THR},
        "methods": methods,
    }


def _eval_pose_pairs(matchers, paths, Ks, Ts, pairs, pair_ids, size, label, verbose) -> dict:
    """The pose protocol's loop and summary: view ``i`` is image ``paths[i]`` with intrinsics
    ``Ks[i]`` and world->camera pose ``Ts[i]``; ``pairs`` the ``(i, j)`` to match."""
    w, h = size
    if w % 32 or h % 32:
        raise ValueError(f"pose protocol: size {w}x{h} must be a multiple of 32")
    cache: Dict[int, Tuple[np.ndarray, np.ndarray]] = {}

    def view(i: int):
        if i not in cache:
            bgr = cv2.imread(paths[i], cv2.IMREAD_COLOR)
            if bgr is None:
                raise FileNotFoundError(f"pose protocol: cannot read {paths[i]}")
            g = to_gray_u8(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
            H0, W0 = g.shape
            cache[i] = (resize_u8(g, w, h), scale_intrinsics(Ks[i], w / W0, h / H0))
            if len(cache) > 64:
                cache.pop(next(iter(cache)))
        return cache[i]

    names = unique_names(matchers)
    per = {n: [] for n in names}
    prog = Progress(label, len(pairs), verbose)
    for p, (i, j) in zip(pair_ids, pairs):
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
            d_px = M.epipolar_distance_px(k0, k1, T, K0, K1)
            for t in EPI_PX:
                r[f"epi@{t}px"] = float(np.mean(d_px < t)) if len(d_px) else 0.0
            r["median_epi_px"] = float(np.median(d_px)) if len(d_px) else None
            r["wall_ms"] = wall
            r["reported_ms"] = rep
            r["fine_fpn_work"] = fpn_work(m)
            per[name].append(r)
            bits.append(f"{name} {r['matches']} m, err {r['err']:.2f} deg")
        prog(f"pair {p} ({i},{j}): " + "; ".join(bits))
    methods = {}
    for name in names:
        rows = per[name]
        errs = [r["err"] for r in rows]
        s = {"pairs": len(rows)}
        s.update(M.error_auc(errs, POSE_AUC_DEG))
        s["matches"] = mean_skip_none([r["matches"] for r in rows])
        s["epi_prec"] = mean_skip_none([r["epi_prec"] for r in rows])
        for t in EPI_PX:
            s[f"epi@{t}px"] = mean_skip_none([r[f"epi@{t}px"] for r in rows])
        s["median_epi_px"] = median_skip_none([r["median_epi_px"] for r in rows])
        s["median_err"] = median_skip_none(errs)
        by_order = [M.error_auc([r["order_errs"][k] for r in rows], POSE_AUC_DEG) for k in range(RANSAC_ORDERS)]
        s["auc_orders"] = by_order
        mean = {f"auc@{t}": mean_skip_none([a[f"auc@{t}"] for a in by_order]) for t in POSE_AUC_DEG}
        s.update({f"{k}_orders_mean": v for k, v in mean.items()})
        a5 = [a["auc@5"] for a in by_order] if by_order else [float("nan")]
        s["auc_orders_summary"] = ("/".join(f"{100 * mean[f'auc@{t}']:.1f}" for t in POSE_AUC_DEG)
                                   + f" (AUC@5 {100 * min(a5):.1f}-{100 * max(a5):.1f})")
        s["failures"] = int(sum(1 for e in errs if not np.isfinite(e)))
        s["wall_ms"] = mean_skip_none([r["wall_ms"] for r in rows])
        s["reported_ms"] = mean_skip_none([r["reported_ms"] for r in rows])
        s["fine_fpn_work"] = median_skip_none([r["fine_fpn_work"] for r in rows])
        s["per_pair"] = rows
        methods[name] = s
    return methods
