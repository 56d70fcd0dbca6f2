"""``train --arch loftr`` (MatchGS_LoFTR, ``matchgs_train.loftr_model``): a smoke run with every
loss (coarse focal, LoFTR's fine l2 with std weighting, the patch-voxel InfoNCE through the
patch head on LoFTR's coarse features) on tiny synthetic splat pairs, resume, and the export
to ``.mgw``: ``matchgs match`` on the exported file against the PyTorch model's own matches, with
the bars of ``runtime/tests/loftr_parity.rs``. Skips without torch/kornia (and the parity test
without a ``matchgs`` binary)."""
import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("kornia")
cv2 = pytest.importorskip("cv2")

from matchgs_train import data as D  # noqa: E402

SIZE = (128, 96)  # W, H


def _texture(rng, size=SIZE):
    """Smooth random texture (a few octaves of upsampled noise), float32 in [0, 1]."""
    W, H = size
    img = np.zeros((H, W), np.float32)
    for cells, amp in ((4, 1.0), (12, 0.6), (32, 0.35), (96, 0.2)):
        n = rng.random((max(2, cells * H // W), cells)).astype(np.float32)
        img += amp * cv2.resize(n, (W, H), interpolation=cv2.INTER_CUBIC)
    img -= img.min()
    return img / img.max()


class PlaneScenes:
    """In-memory stand-in for ``data.SplatScenes``: a textured plane z = 2 seen by camera 0
    (the world frame) and by camera 1 (a small rotation and translation), image 1 the exact
    plane-induced warp of image 0, depth of both views, and Gaussians on the plane with their
    voxel indices (what ``matchgs datagen run`` writes), two scenes."""

    def __init__(self, size=SIZE):
        self.size = size
        W, H = size
        self.K = np.array([[100.0, 0, (W - 1) / 2], [0, 100.0, (H - 1) / 2], [0, 0, 1]])
        g = np.random.default_rng(123)
        P = 3000
        xy = np.stack([g.uniform(-1.4, 1.4, P), g.uniform(-1.1, 1.1, P)], 1)
        pos = np.concatenate([xy, np.full((P, 1), 2.0)], 1)
        feats = np.zeros((P, 59), np.float32)
        feats[:, 0:3] = pos
        feats[:, 3] = g.uniform(0.3, 1.0, P)
        feats[:, 4:52] = g.normal(0, 0.5, (P, 48))
        feats[:, 52:55] = g.uniform(0.01, 0.05, (P, 3))
        q = g.normal(size=(P, 4))
        feats[:, 55:59] = q / np.linalg.norm(q, axis=1, keepdims=True)
        self.origin, self.voxel = np.array([-1.5, -1.2, 1.9]), 0.05
        v0 = np.floor((pos - self.origin) / self.voxel).astype(np.int64)
        vox = np.stack([v0 >> s for s in range(4)], 1)
        self.gaussians = dict(index=np.arange(P), features=feats, voxels=vox, origin=self.origin,
                              voxel_size=self.voxel)

    def sample(self, rng):
        W, H = self.size
        K = self.K
        a, b = rng.uniform(-0.08, 0.08, 2)
        Ry = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
        Rz = np.array([[np.cos(b), -np.sin(b), 0], [np.sin(b), np.cos(b), 0], [0, 0, 1]])
        T = np.eye(4)
        T[:3, :3] = Rz @ Ry
        T[:3, 3] = [rng.uniform(-0.15, 0.15), rng.uniform(-0.1, 0.1), rng.uniform(-0.2, 0.2)]
        n, d = np.array([0, 0, 1.0]), 2.0  # plane n . X = d in camera 0
        Hm = K @ (T[:3, :3] + np.outer(T[:3, 3], n) / d) @ np.linalg.inv(K)
        im0 = _texture(rng)
        im1 = cv2.warpPerspective(im0, Hm, (W, H), flags=cv2.INTER_LINEAR, borderValue=0)
        depth0 = np.full((H, W), 2.0, np.float32)
        yy, xx = np.mgrid[0:H, 0:W]
        ray = np.stack([xx, yy, np.ones_like(xx)], -1).reshape(-1, 3) @ np.linalg.inv(K).T
        n1 = T[:3, :3] @ n
        d1 = n1 @ (T[:3, :3] @ (n * d) + T[:3, 3])
        depth1 = (d1 / (ray @ n1)).reshape(H, W).astype(np.float32)
        scene = int(rng.integers(2))
        return D.Sample(D.augment(im0, rng, 0.3), D.augment(im1, rng, 0.3), "splat", depth0=depth0, depth1=depth1,
                        K0=K, K1=K, T01=T, T0=np.eye(4), scene=scene, gaussians=self.gaussians)


def _trainer(out, steps, extra=()):
    from matchgs_train import train
    a = train.parse_args(["--out", str(out), "--arch", "loftr-tiny", "--size", "x".join(map(str, SIZE)),
                          "--steps", str(steps), "--coarse-steps", "1", "--ckpt-every", "2", "--quiet",
                          "--threads", "1", "--no-bf16", "--warmup", "1", "--batch", "2", "--fine-matches", "32",
                          "--align-matches", "48", *extra])
    torch.set_num_threads(1)
    t = train.Trainer(a)
    t.splat, t.share = PlaneScenes(), 0.5  # half splat pairs (alignment), half photo homographies
    return t


def test_loftr_ground_truth_of_a_shift():
    """A shift by (2, 1) px: window-0 centre 8x lands 2 px right of, 1 px below cell j's grid
    point, (0.5, 0.25) window radii (a radius is 2 fine pixels of 2 px); a point that leaves the
    image (the first cell under a shift left) has none."""
    img = np.zeros((96, 128), np.float32)
    for t, want in (((2.0, 1.0), (0.5, 0.25)), ((-3.0, 2.0), (-0.75, 0.5))):
        s = D.Sample(img, img, "homography", H=np.array([[1, 0, t[0]], [0, 1, t[1]], [0, 0, 1.0]]))
        i, j = D.coarse_gt(s)
        gt, valid = D.loftr_fine_gt(s, i, j, 128 // 8)
        assert (i == j).all() and np.allclose(gt[valid], want)
        assert valid[i % 16 > 0].all() and valid.all() == (t[0] >= 0)
        assert (gt[~valid] == 0).all()


def test_loftr_fine_loss_is_upstreams_l2_with_std_weights():
    from matchgs_train.losses import loftr_fine_loss
    expec = torch.tensor([[0.1, 0.0, 0.5], [0.0, 0.2, 0.25], [0.3, 0.3, 1.0], [0.0, 0.0, 0.1]])
    gt = torch.tensor([[0.0, 0.0], [0.0, 0.0], [0.5, 0.2], [1.5, 0.0]])  # the last is off the window
    valid = torch.tensor([True, True, True, True])
    loss, _ = loftr_fine_loss(expec, gt, valid)
    inv = 1 / expec[:, 2]
    w = inv / inv.mean()
    err = torch.tensor([0.01, 0.04, 0.04 + 0.01])
    assert loss.item() == pytest.approx((err * w[:3]).mean().item(), rel=1e-6)
    loss2, _ = loftr_fine_loss(expec, gt, torch.tensor([True, False, True, True]))
    assert loss2.item() == pytest.approx((err[[0, 2]] * w[[0, 2]]).mean().item(), rel=1e-6)


def test_loftr_smoke_run_trains_every_part_with_every_loss(tmp_path):
    """Six steps of ``--arch loftr-tiny`` with the alignment: every loss finite and logged, every
    trained part moved (head included; its unused lambda not), then a fixed batch repeated:
    the loss goes down."""
    t = _trainer(tmp_path / "smoke", 6)
    before = {k: v.detach().clone() for k, v in t.model.state_dict().items()}
    assert t.run()
    import csv
    rows = list(csv.DictReader(open(tmp_path / "smoke" / "log.csv")))
    assert len(rows) == 6
    for r in rows:
        assert math.isfinite(float(r["loss"])) and math.isfinite(float(r["coarse"]))
    full = [r for r in rows if r["fine2"]]
    assert len(full) == 5 and all(math.isfinite(float(r["fine2"])) for r in full)
    aligned = [r for r in rows if r["nce_v"]]
    assert aligned and all(math.isfinite(float(r["nce_v"])) and math.isfinite(float(r["nce_q"])) for r in aligned)
    after = t.model.state_dict()
    for part in ("loftr.backbone.conv1.weight", "loftr.loftr_coarse.layers.0.q_proj.weight",
                 "loftr.fine_preprocess.merge_feat.weight", "loftr.loftr_fine.layers.1.mlp.0.weight",
                 "head.transform.weight", "head.proj.weight"):
        assert not torch.equal(before[part], after[part]), part
    assert torch.equal(before["head.lambda"], after["head.lambda"])
    # The exported state dict is kornia's LoFTR, without the head.
    from safetensors.torch import load_file
    sd = load_file(str(tmp_path / "smoke" / "model.safetensors"))
    assert "backbone.conv1.weight" in sd and not any(k.startswith(("head.", "patch_head.")) for k in sd)

    # A fixed batch, repeated: the loss falls.
    t2 = _trainer(tmp_path / "fixed", 100, ["--coarse-steps", "0", "--lr", "3e-3"])
    t2.model.train()
    losses = [t2.train_step(np.random.default_rng([7, 0]))["loss"] for _ in range(8)]
    assert all(math.isfinite(v) for v in losses)
    assert losses[-1] < 0.9 * losses[0], losses


def test_loftr_resumed_run_is_the_same_run(tmp_path):
    _trainer(tmp_path / "straight", 4).run()
    _trainer(tmp_path / "resumed", 2).run()
    _trainer(tmp_path / "resumed", 4).run()
    a = torch.load(tmp_path / "straight" / "final.pt", weights_only=False)
    b = torch.load(tmp_path / "resumed" / "final.pt", weights_only=False)
    assert a["arch"]["kind"] == "loftr"
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k


def test_loftr_fine_only_training_and_what_is_refused(tmp_path):
    """``--init`` a LoFTR checkpoint with ``--train fine``: only ``fine_preprocess`` and
    ``loftr_fine`` move. A ``.mgw`` start is refused for LoFTR by name."""
    base = _trainer(tmp_path / "base", 2, ["--align", "none"])
    base.run()
    t = _trainer(tmp_path / "fine", 2, ["--align", "none", "--train", "fine", "--init",
                                        str(tmp_path / "base" / "final.pt")])
    t.run()
    before = torch.load(tmp_path / "base" / "final.pt", weights_only=False)["model"]
    after = torch.load(tmp_path / "fine" / "final.pt", weights_only=False)["model"]
    fine = ("loftr.fine_preprocess.", "loftr.loftr_fine.")
    for k in before:
        if k.startswith(fine) and k.endswith("weight"):
            assert not torch.equal(before[k], after[k]), k
        elif not k.startswith(fine):
            assert torch.equal(before[k], after[k]), k
    with pytest.raises(SystemExit, match="EfficientLoFTR architectures only"):
        _trainer(tmp_path / "mgw", 1, ["--align", "none", "--init", str(tmp_path / "x.mgw")])


@pytest.fixture(scope="module")
def trained_loftr(tmp_path_factory):
    """A ``loftr-tiny`` run of 40 steps with the alignment (its final.pt)."""
    out = tmp_path_factory.mktemp("loftr") / "run"
    t = _trainer(out, 40, ["--coarse-steps", "10", "--warmup", "5"])
    assert t.run()
    return out / "final.pt"


def test_loftr_export_parity_with_matchgs(trained_loftr, tmp_path, matchgs_bin):
    """The trained model exported (``export.to_mgw``: ``matchgs convert --strict`` of kornia's
    state dict with the configuration in the metadata), then ``matchgs match`` against the
    PyTorch model (kornia ``LoFTR.forward``, eval, f32) on two real pairs, at upstream's
    threshold (0.2: none to a few matches after 40 steps) and at 1e-4 and 1e-5 (about 70 to 150,
    above the underflow of the smallest confidences): coarse match Jaccard >= 0.99 and 99 % of the
    common matches' fine points within 1e-3 px (``runtime/tests/loftr_parity.rs``)."""
    from matchgs_train.arch import load_matcher
    from matchgs_train.export import cli_matches, compare, fixture_pairs, to_mgw, torch_matches
    torch.set_num_threads(1)
    matcher = load_matcher(str(trained_loftr))
    assert matcher.kind == "loftr"
    mgw = tmp_path / "loftr_tiny.mgw"
    to_mgw(matcher, str(mgw), binary=matchgs_bin)
    import subprocess
    info = subprocess.run([matchgs_bin, "inspect", str(mgw)], capture_output=True, text=True, check=True).stdout
    assert "assumed" not in info
    model = matcher.inference_model()
    assert model.output_offset == 0.0
    report = {}
    for name, im0, im1 in fixture_pairs():
        for thr in (None, 1e-4, 1e-5):
            if thr is not None:
                model.coarse_matching.thr = thr
            ref = torch_matches(model, im0, im1)
            k, ij = cli_matches(matchgs_bin, str(mgw), im0, im1, offset=0.0, threshold=thr)
            report[(name, thr)] = compare(ref, k, ij)
        model.coarse_matching.thr = 0.2
    print(report)
    low = [r for (_, thr), r in report.items() if thr is not None]
    assert all(r["ref"] >= 50 for r in low), report  # the comparison is not vacuous
    for key, r in report.items():
        assert r["jaccard"] >= 0.99 and r["within_1e3"] >= 0.99, (key, r)
