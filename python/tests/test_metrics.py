"""Tests of python/matchgs_train/metrics.py and of the evaluation protocols' conventions.

Run: ``python -m pytest python/tests/test_metrics.py -q`` (a few seconds; the Rust CLI
comparisons are skipped without a matchgs binary, see conftest.py, and the PyTorch ones without
torch).
"""
from __future__ import annotations

import math
import os
import re

import cv2
import numpy as np
import pytest

from matchgs_train import eval as E
from matchgs_train import metrics as M
from matchgs_train.matchers import MgwMatcher, SiftMatcher, TorchMatcher

cv2.setNumThreads(1)

_REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
_MGW = os.path.join(_REPO, "examples", "data", "small_random.mgw")
_DEFAULT_MGW = os.path.join(_REPO, "models", "matchgs_default.mgw")


# ----------------------------------------------------------------------------------------------
# AUC
# ----------------------------------------------------------------------------------------------
def _loftr_auc(errors, thresholds):
    """The upstream formula, written with lists as upstream does."""
    errors = [0] + sorted(list(errors))
    recall = list(np.linspace(0, 1, len(errors)))
    out = []
    for thr in thresholds:
        last = np.searchsorted(errors, thr)
        y = recall[:last] + [recall[last - 1]]
        x = errors[:last] + [thr]
        out.append(np.trapezoid(y, x) / thr)
    return out


def test_auc_known_values():
    a = M.error_auc([1.0, 2.0, 3.0, math.inf], [2, 5])
    assert a["auc@2"] == pytest.approx(0.1875)
    assert a["auc@5"] == pytest.approx(0.525)


def test_auc_edge_cases():
    assert M.error_auc([0.0, 0.0], [5])["auc@5"] == pytest.approx(1.0)
    assert M.error_auc([math.inf] * 3, [5])["auc@5"] == 0.0
    assert M.error_auc([], [5, 10]) == {"auc@5": 0.0, "auc@10": 0.0}
    # nan counts as a failure (inf); failures stay in the denominator
    assert M.error_auc([1.0, math.nan], [10])["auc@10"] == pytest.approx(M.error_auc([1.0, math.inf], [10])["auc@10"])
    assert M.error_auc([1.0, math.inf], [10])["auc@10"] == pytest.approx(0.5 * M.error_auc([1.0], [10])["auc@10"])


def test_auc_matches_upstream_formula():
    rng = np.random.default_rng(3)
    e = list(rng.exponential(6.0, 57)) + [math.inf] * 5
    ours = M.error_auc(e, [5, 10, 20])
    ref = _loftr_auc(e, [5, 10, 20])
    assert [ours["auc@5"], ours["auc@10"], ours["auc@20"]] == pytest.approx(ref)


# ----------------------------------------------------------------------------------------------
# Relative pose
# ----------------------------------------------------------------------------------------------
def _scene(rng, n=120):
    """Noise-free points seen by two cameras with different K; returns k0, k1, K0, K1, T_0to1."""
    X0 = np.concatenate([rng.uniform(-2, 2, (n, 2)), rng.uniform(4, 8, (n, 1))], 1)  # camera-0 frame
    R, _ = cv2.Rodrigues(np.array([0.05, -0.12, 0.03]))
    t = np.array([-0.8, 0.1, 0.2])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    X1 = X0 @ R.T + t
    K0 = np.array([[580.0, 0, 319.5], [0, 575.0, 239.5], [0, 0, 1]])
    K1 = np.array([[620.0, 0, 330.2], [0, 618.0, 250.7], [0, 0, 1]])
    k0 = (X0 @ K0.T)[:, :2] / X0[:, 2:]
    k1 = (X1 @ K1.T)[:, :2] / X1[:, 2:]
    return k0, k1, K0, K1, T


def test_pose_exact_correspondences():
    k0, k1, K0, K1, T = _scene(np.random.default_rng(0))
    r = M.pose_error(k0, k1, K0, K1, T)
    assert r["R_err"] < 1e-3 and r["t_err"] < 1e-3 and r["err"] == max(r["R_err"], r["t_err"])
    assert r["inliers"] == len(k0)
    R, t, mask = M.estimate_pose(k0, k1, K0, K1)
    assert np.allclose(R, T[:3, :3], atol=1e-5)
    assert np.allclose(t, T[:3, 3] / np.linalg.norm(T[:3, 3]), atol=1e-5) or \
        np.allclose(-t, T[:3, 3] / np.linalg.norm(T[:3, 3]), atol=1e-5)


def test_pose_order_seed_keeps_the_callers_order():
    k0, k1, K0, K1, T = _scene(np.random.default_rng(2))
    bad = np.arange(0, len(k1), 7)
    k1 = k1.copy()
    k1[bad] += 40.0  # outliers at known indices
    R, t, mask = M.estimate_pose(k0, k1, K0, K1, order_seed=5)
    assert not mask[bad].any() and mask.sum() == len(k0) - len(bad)
    r = M.pose_error(k0, k1, K0, K1, T, order_seed=5)
    assert r["err"] < 1e-3 and r["inliers"] == len(k0) - len(bad)


class _ExactMatcher:
    """Returns the exact projections of one point cloud into the two views it is shown (a view is
    recognised by its image), in a fixed order: what a perfect matcher would give."""

    name = "exact"
    last_reported_ms = None

    def __init__(self, images, Ks, Ts, X):
        self.views = {im.tobytes(): (K, T) for im, K, T in zip(images, Ks, Ts)}
        self.X = X

    def _project(self, img):
        K, T = self.views[img.tobytes()]
        Xc = self.X @ T[:3, :3].T + T[:3, 3]
        return (Xc @ K.T)[:, :2] / Xc[:, 2:]

    def match(self, img0, img1):
        return self._project(img0), self._project(img1), np.ones(len(self.X))


def test_dataset_protocol_reports_every_ransac_order(tmp_path):
    rng = np.random.default_rng(3)
    w, h = 640, 480
    images = [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for _ in range(3)]
    K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
    Ts = []
    for k in range(3):
        R, _ = cv2.Rodrigues(np.array([0.02 * k, -0.08 * k, 0.01]))
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, [0.5 * k, 0.05 * k, 0.0]
        Ts.append(T)
    os.makedirs(tmp_path / "images")
    for k, im in enumerate(images):
        cv2.imwrite(str(tmp_path / "images" / f"{k:06d}.png"), im[..., ::-1])
    np.save(tmp_path / "intrinsics.npy", np.stack([K] * 3))
    np.save(tmp_path / "poses.npy", np.stack(Ts))
    np.save(tmp_path / "pairs.npy", np.array([[0, 1], [1, 2], [0, 2]]))
    X = np.concatenate([rng.uniform(-3, 3, (300, 2)), rng.uniform(6, 12, (300, 1))], 1)
    gray = [E.to_gray_u8(im) for im in images]
    res = E.eval_dataset([_ExactMatcher(gray, [K] * 3, Ts, X)], str(tmp_path), verbose=False)
    s = res["methods"]["exact"]
    assert s["pairs"] == 3 and s["failures"] == 0
    assert len(s["auc_orders"]) == E.RANSAC_ORDERS
    assert all(len(r["order_errs"]) == E.RANSAC_ORDERS for r in s["per_pair"])
    assert max(e for r in s["per_pair"] for e in r["order_errs"]) < 0.05
    assert s["auc@5_orders_mean"] > 0.99 and s["auc@5"] > 0.99
    a5, a10, a20, lo, hi = (float(v) for v in re.fullmatch(
        r"([\d.]+)/([\d.]+)/([\d.]+) \(AUC@5 ([\d.]+)-([\d.]+)\)", s["auc_orders_summary"]).groups())
    assert a5 == pytest.approx(100 * s["auc@5_orders_mean"], abs=0.05) and lo <= a5 <= hi and a20 >= a10 >= a5


def test_pose_failures_and_sign():
    k0, k1, K0, K1, T = _scene(np.random.default_rng(1))
    assert M.estimate_pose(k0[:4], k1[:4], K0, K1) is None
    r = M.pose_error(k0[:4], k1[:4], K0, K1, T)
    assert math.isinf(r["err"]) and r["inliers"] == 0
    # t's sign is folded: min(a, 180 - a)
    t_err, R_err = M.relative_pose_error(T, T[:3, :3], -T[:3, 3])
    assert t_err == pytest.approx(0.0, abs=1e-6) and R_err == pytest.approx(0.0, abs=1e-6)
    # a known rotation error
    R5, _ = cv2.Rodrigues(np.array([0.0, 0.0, math.radians(5.0)]))
    t_err, R_err = M.relative_pose_error(T, R5 @ T[:3, :3], T[:3, 3])
    assert R_err == pytest.approx(5.0, abs=1e-6)


def test_epipolar_distance():
    k0, k1, K0, K1, T = _scene(np.random.default_rng(2))
    d = M.symmetric_epipolar_distance(k0, k1, T, K0, K1)
    assert np.all(d < 1e-12)
    assert M.epipolar_precision(k0, k1, T, K0, K1) == 1.0
    # scale of t does not matter
    T2 = T.copy()
    T2[:3, 3] *= 7.0
    k1b = k1 + np.array([0.0, 15.0])  # 15 px off
    assert np.allclose(M.symmetric_epipolar_distance(k0, k1b, T, K0, K1),
                       M.symmetric_epipolar_distance(k0, k1b, T2, K0, K1))
    assert M.epipolar_precision(k0[:0], k1[:0], T, K0, K1) == 0.0


# ----------------------------------------------------------------------------------------------
# Homography
# ----------------------------------------------------------------------------------------------
def test_homography_corner_error():
    H = E.random_homography(640, 480, np.random.default_rng(5))
    assert M.homography_corner_error(H, H, 640, 480) == pytest.approx(0.0, abs=1e-9)
    assert M.homography_corner_error(None, H, 640, 480) == math.inf
    Tr = np.array([[1.0, 0, 3], [0, 1, 4], [0, 0, 1]])
    assert M.homography_corner_error(Tr @ H, H, 640, 480) == pytest.approx(5.0)
    # exact correspondences through the RANSAC solver
    rng = np.random.default_rng(6)
    k0 = rng.uniform([0, 0], [639, 479], (200, 2))
    k1 = cv2.perspectiveTransform(k0[None], H)[0]
    assert np.all(M.homography_reprojection_error(k0, k1, H) < 1e-6)
    H_est = M.estimate_homography(k0, k1, rng.uniform(size=200), max_matches=50)
    assert M.homography_corner_error(H_est, H, 640, 480) < 1e-3
    assert M.estimate_homography(k0[:3], k1[:3]) is None
    # the oracle fit ignores a gross outlier (the ground truth rejects it) and fits the rest exactly
    k1_bad = k1.copy()
    k1_bad[:20] += 40.0
    assert M.homography_corner_error(M.oracle_homography(k0, k1_bad, H), H, 640, 480) < 1e-3
    assert M.oracle_homography(k0[:23], k1_bad[:23], H) is None  # 3 ground-truth inliers
    assert M.oracle_homography(k0[:24], k1_bad[:24], H) is not None  # 4
    # a shuffled input order: exact matches still give H; on noisy ones the order changes the
    # answer (OpenCV's RANSAC draws its samples with a fixed seed), the same seed reproduces it
    assert M.homography_corner_error(M.estimate_homography(k0, k1, order_seed=3), H, 640, 480) < 1e-3
    noisy = k1 + rng.normal(0, 1.0, k1.shape)
    a, b = (M.estimate_homography(k0, noisy, order_seed=s) for s in (1, 2))
    assert not np.allclose(a, b) and np.array_equal(a, M.estimate_homography(k0, noisy, order_seed=1))


def test_homography_pair_convention_and_determinism():
    rng = np.random.default_rng(11)
    img0 = np.zeros((480, 640), np.uint8)
    img0[200, 300] = 255  # an impulse at (x, y) = (300, 200)
    H = E.random_homography(640, 480, rng)
    w = cv2.warpPerspective(img0.astype(np.float32), H, (640, 480), flags=cv2.INTER_LINEAR)
    ys, xs = np.nonzero(w > 0)
    centroid = np.array([np.average(xs, weights=w[ys, xs]), np.average(ys, weights=w[ys, xs])])
    expect = cv2.perspectiveTransform(np.array([[[300.0, 200.0]]]), H)[0, 0]
    assert np.linalg.norm(centroid - expect) < 0.35  # H maps image-0 to image-1 pixel indices
    a = E.homography_pair("coffee", E.pair_rng(1, "coffee", 0))
    b = E.homography_pair("coffee", E.pair_rng(1, "coffee", 0))
    assert a[0].shape == (480, 640) and a[0].dtype == np.uint8 and a[1].dtype == np.uint8
    assert np.array_equal(a[1], b[1]) and np.array_equal(a[2], b[2])
    c = E.homography_pair("coffee", E.pair_rng(1, "coffee", 1))
    assert not np.array_equal(a[2], c[2])


# ----------------------------------------------------------------------------------------------
# Stereo
# ----------------------------------------------------------------------------------------------
def test_stereo_correct():
    disp = np.full((40, 60), 10.0)
    disp[5, 5] = np.inf
    disp[6, 6] = np.nan
    disp[7, 7] = 0.0
    k0 = np.array([[20.0, 10.0], [20.4, 10.4], [5.0, 5.0], [6.2, 5.8], [7.0, 7.0], [30.0, 12.0],
                   [-3.0, 1.0], [59.6, 3.0], [25.0, 20.0]])
    k1 = k0 - np.array([10.0, 0.0])
    k1[5] += [2.5, 0.0]   # 2.5 px off in x
    k1[8] += [0.0, -1.5]  # 1.5 px off in y
    valid, correct = M.stereo_correct(k0, k1, disp, 1.0)
    # (6.2, 5.8) rounds to the nan pixel (row 6, col 6); (59.6, 3) rounds outside the image
    assert valid.tolist() == [True, True, False, False, False, True, False, False, True]
    assert correct.tolist() == [True, True, False, False, False, False, False, False, False]
    _, c3 = M.stereo_correct(k0, k1, disp, 3.0)
    assert c3.tolist() == [True, True, False, False, False, True, False, False, True]
    v, dx, dy = M.stereo_errors(k0, k1, disp)
    assert dx[5] == pytest.approx(2.5) and dy[8] == pytest.approx(-1.5) and np.isnan(dy[2])
    # half-up rounding: x = 20.5 samples column 21
    disp2 = np.full((40, 60), 10.0)
    disp2[10, 21] = 12.0
    _, dx2, _ = M.stereo_errors(np.array([[20.5, 10.0]]), np.array([[8.5, 10.0]]), disp2)
    assert dx2[0] == pytest.approx(0.0)


# ----------------------------------------------------------------------------------------------
# Frame conventions of the protocols
# ----------------------------------------------------------------------------------------------
def test_pixel_centre_rescale_consistency():
    K = np.array([[500.0, 0, 319.5], [0, 505.0, 239.5], [0, 0, 1]])
    X = np.array([[0.3, -0.2, 2.0], [-1.0, 0.5, 4.0]])
    k = (X @ K.T)[:, :2] / X[:, 2:]
    Ks = E.scale_intrinsics(K, 320 / 640, 256 / 480)
    ks = (X @ Ks.T)[:, :2] / X[:, 2:]
    assert np.allclose(E.to_original(ks, (320, 256), (640, 480)), k)
    # the image centre stays the image centre
    assert Ks[0, 2] == pytest.approx((320 - 1) / 2) and Ks[1, 2] == pytest.approx((256 - 1) / 2)


def test_motorcycle_gt_geometry():
    K0, K1 = E.motorcycle_K()
    T = E.motorcycle_T_0to1()
    c = E.MOTORCYCLE_CALIB
    # a left pixel with disparity d at depth Z = f B / (d + doffs) lands at x - d in the right image
    x, y, d = 400.0, 200.0, 30.0
    Z = c["f"] * (c["baseline_mm"] / 1000.0) / (d + c["doffs"])
    X0 = np.linalg.inv(K0) @ np.array([x, y, 1.0]) * Z
    X1 = T[:3, :3] @ X0 + T[:3, 3]
    p1 = K1 @ X1
    assert p1[0] / p1[2] == pytest.approx(x - d) and p1[1] / p1[2] == pytest.approx(y)


# ----------------------------------------------------------------------------------------------
# Protocol sanity with SIFT (known-good numbers) and the learned matchers' conventions
# ----------------------------------------------------------------------------------------------
def test_sift_protocol_sanity():
    m = SiftMatcher()
    mot = E.eval_motorcycle([m], verbose=False)["methods"]["sift"]
    assert mot["pck@3"] > 0.85 and mot["median_epe"] < 0.6 and mot["err"] < 3.0
    hom = E.eval_homography([m], pairs_per_photo=1, verbose=False)["methods"]["sift"]
    assert hom["median_corner_err"] < 1.0 and hom["prec@3"] > 0.7 and hom["failures"] == 0


def test_torch_and_mgw_agree(matchgs_bin):
    torch = pytest.importorskip("torch")
    torch.set_num_threads(1)
    from matchgs_train.reference import build_model

    t = TorchMatcher(build_model("small_a"))  # = examples/data/small_random.mgw
    g = MgwMatcher(_MGW, binary=matchgs_bin, threads=1, refine="none")  # the network, as PyTorch
    img0, img1, _ = E.homography_pair("rocket", E.pair_rng(0, "rocket", 0), (320, 256))
    a, b = t.match(img0, img1), g.match(img0, img1)
    assert len(a[0]) == len(b[0]) > 0
    order_a = np.lexsort((a[0][:, 0], a[0][:, 1]))
    order_b = np.lexsort((b[0][:, 0], b[0][:, 1]))
    assert np.allclose(a[0][order_a], b[0][order_b], atol=1e-3)
    assert np.allclose(a[1][order_a], b[1][order_b], atol=1e-2)
    assert np.allclose(a[2][order_a], b[2][order_b], atol=1e-3)
    with pytest.raises(ValueError):
        t.match(img0[:250], img1)


def test_default_model_torch_and_mgw_agree_with_the_mutual_pick(matchgs_bin):
    torch = pytest.importorskip("torch")
    torch.set_num_threads(1)
    from matchgs_train import arch as A
    from matchgs_train.mgw import arch_of, read_mgw

    arch = arch_of(read_mgw(_DEFAULT_MGW)[0])
    assert arch["fine_mutual_pick"] and arch["fine_centred"]
    model = A.Matcher(dict(A.ROBOT, **{k: arch[k] for k in ("fine_mutual_pick", "fine_centred", "backbone_deploy")}))
    A.load_mgw_weights(model, _DEFAULT_MGW)
    inference = model.eval().inference_model()
    t = TorchMatcher(inference)
    g = MgwMatcher(_DEFAULT_MGW, binary=matchgs_bin, threads=1, refine="none")
    img0, img1, _ = E.homography_pair("rocket", E.pair_rng(0, "rocket", 0), (320, 256))
    a, b = t.match(img0, img1), g.match(img0, img1)
    assert len(a[0]) == len(b[0]) > 50
    for x, y in zip(a, b):  # the same matches in the same order (ascending coarse cell)
        assert np.allclose(x, y, atol=1e-3)
    # With the CLI's default refinement, against PyTorch followed by the numpy twin.
    from matchgs_train.refine import Refined

    ra, rb = Refined(t, 7).match(img0, img1), MgwMatcher(_DEFAULT_MGW, binary=matchgs_bin, threads=1).match(img0, img1)
    assert np.allclose(ra[0], rb[0], atol=1e-3)
    assert np.mean(np.abs(ra[1] - rb[1]).max(1) < 1e-3) > 0.99
    assert np.mean(np.abs(rb[1] - b[1]).max(1) > 1e-3) > 0.5  # and it did move most points
    # the pick dropped some of upstream's matches, and moved some of the rest
    inference.fine_matching = A.CentredFineMatching(A.FineMatching(inference.fine_matching.inner.config))
    up = t.match(img0, img1)
    assert len(up[0]) > len(a[0])
    kept = {tuple(p) for p in np.round(up[1], 3)}
    assert any(tuple(p) not in kept for p in np.round(a[1], 3))


def test_mgw_matcher_reports_pixel_positions(matchgs_bin):
    """The default model through MgwMatcher on a photo and its OpenCV similarity warp (scale
    1.12, rotation 6 degrees about the centre; cv2.warpAffine samples with pixel centres at
    integers, the OpenCV convention): no offset to add, median error < 0.5 px, inlier mean error
    < 0.15 px per axis (a dropped 3.5 px frame offset would bias it by ~0.8 px in y)."""
    from matchgs_train.mgw import read_mgw

    assert read_mgw(_DEFAULT_MGW)[0]["output.offset"] == 3.5
    img = _astronaut()
    h, w = 256, 320
    img0 = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
    A = cv2.getRotationMatrix2D(((w - 1) / 2, (h - 1) / 2), -6.0, 1.12)
    img1 = cv2.warpAffine(img0, A, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    k0, k1, _ = MgwMatcher(_DEFAULT_MGW, binary=matchgs_bin, threads=1).match(img0, img1)
    assert len(k0) > 100
    err = k1 - (k0 @ A[:, :2].T + A[:, 2])
    norm = np.linalg.norm(err, axis=1)
    assert np.median(norm) < 0.5, np.median(norm)
    bias = err[norm < 3].mean(0)
    assert np.all(np.abs(bias) < 0.15), bias


def _astronaut():
    import skimage.data
    return cv2.cvtColor(skimage.data.astronaut(), cv2.COLOR_RGB2GRAY)


def _write_strecha_camera(path, K, R, C, w, h):
    rows = [K[0], K[1], K[2], [0.0, 0.0, 0.0], R[0], R[1], R[2], C, [w, h]]
    with open(path, "w") as f:
        f.write("\n".join(" ".join(repr(float(v)) for v in r) for r in rows) + "\n")


def test_strecha_cameras_give_the_readme_relative_pose(tmp_path):
    rng = np.random.default_rng(7)
    w, h = 1536, 1024
    K = np.array([[1300.0, 0, 767.5], [0, 1300.0, 511.5], [0, 0, 1]])
    Rs, Cs = [], []
    for k in range(3):
        R, _ = cv2.Rodrigues(rng.normal(0, 0.3, 3))  # camera-to-world
        Rs.append(R)
        Cs.append(rng.normal(0, 2.0, 3))
        cv2.imwrite(str(tmp_path / f"{k:04d}.jpg"), rng.integers(0, 256, (h, w, 3), dtype=np.uint8))
        _write_strecha_camera(tmp_path / f"{k:04d}.jpg.camera", K, R, Cs[k], w, h)
    (tmp_path / "notes.txt").write_text("not a view")
    paths, Ks, Ts = E.load_strecha(str(tmp_path))
    assert [os.path.basename(p) for p in paths] == ["0000.jpg", "0001.jpg", "0002.jpg"]
    assert np.allclose(Ks[1], K)
    X = rng.normal(0, 1, (5, 3))
    for i, j in [(0, 1), (1, 2), (0, 2)]:
        T = Ts[j] @ np.linalg.inv(Ts[i])
        # The README: R_ij = R_j^T R_i, t_ij = R_j^T (C_i - C_j).
        assert np.allclose(T[:3, :3], Rs[j].T @ Rs[i]) and np.allclose(T[:3, 3], Rs[j].T @ (Cs[i] - Cs[j]))
        # And the projection x ~ K R^T (X - C).
        xw = (X - Cs[j]) @ Rs[j] @ K.T
        xt = (X @ Ts[j][:3, :3].T + Ts[j][:3, 3]) @ K.T
        assert np.allclose(xw[:, :2] / xw[:, 2:], xt[:, :2] / xt[:, 2:])
    (tmp_path / "0003.jpg.camera").write_text("1 0 0\n0 1 0\n")  # truncated
    cv2.imwrite(str(tmp_path / "0003.jpg"), np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(ValueError, match="0003.jpg.camera"):
        E.load_strecha(str(tmp_path))
    os.makedirs(tmp_path / "empty")
    with pytest.raises(FileNotFoundError, match="no NNNN.jpg"):
        E.load_strecha(str(tmp_path / "empty"))


def test_strecha_protocol_pairs_every_gap_and_scores_a_perfect_matcher(tmp_path):
    rng = np.random.default_rng(8)
    w, h = 1536, 1024
    K = np.array([[1300.0, 0, 767.5], [0, 1300.0, 511.5], [0, 0, 1]])
    images, Ts = [], []
    for k in range(5):
        R, _ = cv2.Rodrigues(np.array([0.01 * k, 0.05 * k, 0.0]))
        C = np.array([1.0 * k, 0.1 * k, 0.0])
        im = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        (tmp_path / f"{k:04d}.txt").write_text("ignored: not a view")
        cv2.imwrite(str(tmp_path / f"{k:04d}.jpg"), im, [cv2.IMWRITE_JPEG_QUALITY, 100])
        _write_strecha_camera(tmp_path / f"{k:04d}.jpg.camera", K, R, C, w, h)
    paths, Ks, Ts = E.load_strecha(str(tmp_path))
    size = E.STRECHA_SIZE
    Kn = E.scale_intrinsics(K, size[0] / w, size[1] / h)
    for p in paths:
        g = E.to_gray_u8(cv2.cvtColor(cv2.imread(p, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB))
        images.append(E.resize_u8(g, *size))
    # A well-conditioned scene (a narrow baseline against the depth leaves a family of poses
    # within the protocol's 0.5 px, as real pairs can).
    X = np.concatenate([rng.uniform(-4, 6, (300, 1)), rng.uniform(-3, 3, (300, 1)), rng.uniform(4, 9, (300, 1))], 1)
    res = E.eval_strecha([_ExactMatcher(images, [Kn] * 5, list(Ts), X)], str(tmp_path), verbose=False)
    s = res["methods"]["exact"]
    # (i, i+1..3) over 5 views: 4 + 3 + 2 pairs.
    assert [(r["i"], r["j"]) for r in s["per_pair"]] == [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (1, 4),
                                                         (2, 3), (2, 4), (3, 4)]
    assert s["pairs"] == 9 and s["failures"] == 0 and s["auc@5"] > 0.99 and s["auc@5_orders_mean"] > 0.99
    assert s["epi@0.5px"] == 1.0 and s["epi@1.0px"] == 1.0 and s["median_epi_px"] < 1e-6
    assert res["params"]["gaps"] == [1, 2, 3] and res["params"]["size"] == [640, 416]
    md = E.to_markdown({"meta": {}, "sets": {f"strecha:{tmp_path}": res}})
    assert "pairs (i, i+1/2/3)" in md and "| exact |" in md


def test_pixel_epipolar_distance_on_a_rectified_pair():
    K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
    T = np.eye(4)
    T[:3, 3] = [-1.0, 0.0, 0.0]  # rectified: epipolar lines are the image rows
    rng = np.random.default_rng(9)
    k0 = rng.uniform([0, 0], [640, 480], (50, 2))
    dy = rng.uniform(-3, 3, 50)
    k1 = k0 + np.stack([rng.uniform(-40, 0, 50), dy], 1)
    d = M.epipolar_distance_px(k0, k1, T, K, K)
    assert np.allclose(d, np.abs(dy), atol=1e-9)
    assert M.epipolar_distance_px(np.zeros((0, 2)), np.zeros((0, 2)), T, K, K).shape == (0,)
