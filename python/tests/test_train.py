"""Trainer checks (development only; CI never runs Python): ground truth, the InfoNCE loss,
the voxel encoder, and that a resumed run is the same run."""
import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from matchgs_train import data as D  # noqa: E402
from matchgs_train.voxel import VoxelEncoder, info_nce, voxel_keys  # noqa: E402

TINY = dict(num_blocks=[1, 1, 1], block_dims=[16, 16, 32], nhead=2, layer_names=["self", "cross"],
            npe=[832, 832, 832, 832], head=dict(d2=16, d3=8, embed_dim=16, out_dim=16, lam=0.5))


def homography_sample(H, size=(128, 96)):
    img = np.random.default_rng(0).random((size[1], size[0])).astype(np.float32)
    return D.Sample(img, img, "homography", H=H)


def test_identity_homography_gives_every_cell_to_itself():
    s = homography_sample(np.eye(3))
    i, j = D.coarse_gt(s)
    assert len(i) == (96 // 8) * (128 // 8)
    assert (i == j).all()
    row, col, resid, valid = D.fine_gt(s, i, j, 128 // 8)
    assert valid.all() and (np.abs(resid) < 1e-9).all()
    l = np.arange(64)
    assert (row == l // 8).all() and (col == l % 8).all()


def test_translation_by_whole_and_half_pixels():
    H = np.array([[1, 0, 8.0], [0, 1, 3.5], [0, 0, 1]])
    s = homography_sample(H)
    i, j = D.coarse_gt(s)
    wc = 128 // 8
    # cell (x, y) -> pixel (8x+4+8, 8y+4+3.5) rounds to (8x+12, 8y+8): cell (x+1, y+1)
    assert ((j % wc) == (i % wc) + 1).all() and ((j // wc) == (i // wc) + 1).all()
    row, col, resid, valid = D.fine_gt(s, i, j, wc)
    assert np.allclose(resid[valid][:, 0], 0) and np.allclose(np.abs(resid[valid][:, 1]), 0.5)


def test_coarse_ground_truth_is_one_to_one_under_zoom_out():
    H = np.array([[0.6, 0, 20], [0, 0.6, 10], [0, 0, 1]])
    i, j = D.coarse_gt(homography_sample(H))
    assert len(np.unique(j)) == len(j) and len(np.unique(i)) == len(i)


def test_depth_warp_round_trip():
    rng = np.random.default_rng(1)
    K = np.array([[100.0, 0, 63.5], [0, 100.0, 47.5], [0, 0, 1]])
    depth = np.full((96, 128), 2.0, np.float32)  # fronto-parallel plane z = 2
    ang = 0.05
    T = np.eye(4)
    T[:3, :3] = [[np.cos(ang), 0, np.sin(ang)], [0, 1, 0], [-np.sin(ang), 0, np.cos(ang)]]
    T[:3, 3] = [0.1, 0, 0]
    # depth of view 1 from the plane: z1 of the world plane seen by camera 1
    yy, xx = np.mgrid[0:96, 0:128]
    ray = np.stack([xx, yy, np.ones_like(xx)], -1).reshape(-1, 3) @ np.linalg.inv(K).T
    n1 = T[:3, :3] @ np.array([0, 0, 1.0])
    d1 = (n1 @ (T[:3, :3] @ np.array([0, 0, 2.0]) + T[:3, 3]))
    z1 = (d1 / (ray @ n1)).reshape(96, 128).astype(np.float32)
    s = D.Sample(np.zeros((96, 128), np.float32), np.zeros((96, 128), np.float32), "splat",
                 depth0=depth, depth1=z1, K0=K, K1=K, T01=T, T0=np.eye(4))
    pts = np.stack([rng.integers(20, 100, 50), rng.integers(20, 76, 50)], 1)
    p1, v = D.warp(s, pts, True)
    assert v.all()
    back, vb = D.warp(s, np.floor(p1 + 0.5).astype(np.int64), False)
    assert vb.all() and np.abs(back - pts).max() < 1.0  # within the rounding of p1
    # an occluder in view 1 (much nearer) fails the depth-consistency check
    s.depth1 = np.full_like(z1, 0.5)
    assert not D.warp(s, pts, True)[1].any()


def test_info_nce_prefers_aligned_embeddings():
    g = torch.Generator().manual_seed(0)
    v = torch.nn.functional.normalize(torch.randn(32, 16, generator=g), dim=1)
    noise = lambda: 0.1 * torch.randn(32, 16, generator=g)  # noqa: E731
    qa = torch.nn.functional.normalize(v + noise(), dim=1)
    qb = torch.nn.functional.normalize(v + noise(), dim=1)
    group = torch.zeros(32, dtype=torch.long)
    lv, lq = info_nce(v, qa, qb, group, 0.1)
    lv_bad, lq_bad = info_nce(v, qa[torch.randperm(32, generator=g)], qb, group, 0.1)
    assert lv < lv_bad and lq < lq_bad
    # with one correspondence per group there is no negative: the loss is exactly log(2)/log(2) = 0
    lv1, lq1 = info_nce(v, qa, qb, torch.arange(32), 0.1)
    assert abs(lv1.item()) < 1e-5 and abs(lq1.item()) < 1e-5


def test_voxel_encoder_reads_the_right_voxels():
    enc = VoxelEncoder(in_dim=4, width=8, out_dim=8)
    vox = torch.tensor([[[0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0]],
                        [[5, 5, 5], [2, 2, 2], [1, 1, 1], [0, 0, 0]]])
    feats = torch.randn(2, 4)
    q = torch.cat([vox, torch.tensor([[[9, 9, 9], [9, 9, 9], [9, 9, 9], [9, 9, 9]]])])
    out = enc(feats, vox, q)
    assert out.shape == (3, 8) and torch.allclose(out.norm(dim=1), torch.ones(3), atol=1e-5)
    assert voxel_keys(torch.tensor([[-1, 0, 0]])) < voxel_keys(torch.tensor([[0, 0, 0]]))


def _train(out, steps, tmp_path, extra=()):
    from matchgs_train import train
    arch = tmp_path / "tiny.json"
    arch.write_text(json.dumps(TINY))
    a = train.parse_args(["--out", str(out), "--arch", str(arch), "--size", "128x96", "--steps", str(steps),
                          "--coarse-steps", "2", "--align", "none", "--ckpt-every", "2", "--quiet",
                          "--threads", "1", "--no-bf16", "--warmup", "2", *extra])
    torch.set_num_threads(1)
    return train.Trainer(a).run()


def test_a_resumed_run_is_the_same_run(tmp_path):
    _train(tmp_path / "straight", 4, tmp_path)
    _train(tmp_path / "resumed", 2, tmp_path)
    _train(tmp_path / "resumed", 4, tmp_path)  # continues from the step-2 checkpoint
    assert not _train(tmp_path / "until", 4, tmp_path, ["--until", "3"])  # stops inside the schedule
    assert torch.load(tmp_path / "until" / "checkpoint.pt", weights_only=False)["step"] == 3
    with open(tmp_path / "until" / "log.csv", "a") as f:  # rows of steps after the checkpoint (a killed run)
        f.write("3,0,0\n4,0,0\n")
    _train(tmp_path / "until", 4, tmp_path)
    steps = [r.split(",")[0] for r in (tmp_path / "until" / "log.csv").read_text().splitlines()[1:]]
    assert steps == ["0", "1", "2", "3"]
    a = torch.load(tmp_path / "straight" / "final.pt", weights_only=False)["model"]
    for run in ("resumed", "until"):
        b = torch.load(tmp_path / run / "final.pt", weights_only=False)["model"]
        for k in a:
            assert torch.equal(a[k], b[k]), (run, k)


def test_init_starts_from_another_runs_weights(tmp_path):
    _train(tmp_path / "base", 2, tmp_path)
    base = torch.load(tmp_path / "base" / "final.pt", weights_only=False)["model"]
    # Zero steps: the new run's weights are the base run's.
    _train(tmp_path / "init0", 0, tmp_path, ["--init", str(tmp_path / "base" / "final.pt")])
    got = torch.load(tmp_path / "init0" / "final.pt", weights_only=False)["model"]
    assert all(torch.equal(base[k], got[k]) for k in base)
    fresh = torch.load(tmp_path / "base" / "checkpoint.pt", weights_only=False)
    assert fresh["config"]["init"] is None
    # A checkpoint of another architecture is refused by name.
    other = tmp_path / "other.pt"
    torch.save({"model": {"bogus.weight": torch.zeros(1)}}, other)
    with pytest.raises(SystemExit, match="do not fit"):
        _train(tmp_path / "bad", 1, tmp_path, ["--init", str(other)])


def test_resume_with_other_options_is_refused(tmp_path):
    _train(tmp_path / "r", 2, tmp_path)
    from matchgs_train import train
    a = train.parse_args(["--out", str(tmp_path / "r"), "--arch", "robot", "--steps", "4", "--quiet"])
    with pytest.raises(SystemExit):
        train.Trainer(a).run()


@pytest.mark.parametrize("centred,temperature", [(False, 10.0), (True, 10.0), (True, 1.0)])
def test_inference_stage2_equals_training_expectation(centred, temperature):
    """The deploy model's fine matching (upstream FineMatching, rolled when centred) computes the
    stage-2 expectation the trainer supervises, at the stage-1 pixel it picks, with the
    architecture's regression temperature."""
    from matchgs_train.arch import Matcher
    torch.manual_seed(0)
    model = Matcher(dict(TINY, fine_centred=centred, regress_temperature=temperature))
    assert model.local_temperature == temperature
    fm = model.inference_model().fine_matching
    M, C = 40, TINY["block_dims"][1]
    w0, w1 = torch.randn(M, 64, C), torch.randn(M, 100, C)
    data = dict(hw0_i=(64, 64), hw0_f=(64, 64), bs=1, mconf=torch.ones(M),
                mkpts0_c=torch.zeros(M, 2), mkpts1_c=torch.zeros(M, 2), b_ids=torch.zeros(M, dtype=torch.long))
    with torch.no_grad():
        fm(w0, w1, data)
        _, ff = model.fine_scores(w0, w1)
        l, q = data["idx_l"][:, 0], data["idx_r"][:, 0]
        want = model.expectation(ff, torch.arange(M), l, q // 8, q % 8)
    got = data["mkpts1_f"] - data["mkpts1_c"]
    assert torch.allclose(got, want, atol=1e-5)
    # The two windows really differ.
    other = Matcher(dict(TINY, fine_centred=not centred, regress_temperature=temperature))
    other.load_state_dict(model.state_dict())
    with torch.no_grad():
        _, ff = other.fine_scores(w0, w1)
        alt = other.expectation(ff, torch.arange(M), l, q // 8, q % 8)
    assert (alt - want).abs().max() > 1e-2


def test_init_from_mgw_round_trips_and_fine_only_training_freezes_the_rest(tmp_path, matchgs_bin):
    from matchgs_train.arch import load_matcher
    from matchgs_train.export import to_mgw
    from matchgs_train.mgw import read_mgw
    _train(tmp_path / "base", 2, tmp_path)
    exported = tmp_path / "base.mgw"
    to_mgw(load_matcher(str(tmp_path / "base" / "final.pt")), str(exported), binary=matchgs_bin)
    # .mgw -> trainer (fused backbone) -> .mgw gives the same bytes.
    _train(tmp_path / "init0", 0, tmp_path, ["--init", str(exported)])
    again = tmp_path / "again.mgw"
    start = load_matcher(str(tmp_path / "init0" / "final.pt"))
    assert start.arch["backbone_deploy"]
    to_mgw(start, str(again), binary=matchgs_bin)
    assert again.read_bytes() == exported.read_bytes()
    # int8 files read back dequantised, within half a quantisation step of the f32 weights.
    to_mgw(start, str(tmp_path / "int8.mgw"), "int8", matchgs_bin)
    _, f32 = read_mgw(str(exported))
    _, q = read_mgw(str(tmp_path / "int8.mgw"), verify=True)
    w = f32["loftr_coarse.layers.0.mlp.0.weight"]
    step = np.abs(w).max(1, keepdims=True) / 127
    assert np.all(np.abs(q["loftr_coarse.layers.0.mlp.0.weight"] - w) <= step / 2 + 1e-7)
    # --train fine: only the fine FPN moves.
    _train(tmp_path / "fine", 2, tmp_path, ["--init", str(exported), "--train", "fine"])
    before = start.state_dict()
    after = load_matcher(str(tmp_path / "fine" / "final.pt")).state_dict()
    for k in before:
        same = torch.equal(before[k], after[k])
        if k.startswith("loftr.fine_preprocess.") and k.endswith("weight"):
            assert not same, k
        elif not k.startswith("loftr.fine_preprocess."):
            assert same, k
    # Such a run's checkpoint starts another run (its fused backbone carried over).
    _train(tmp_path / "chain", 0, tmp_path, ["--init", str(tmp_path / "fine" / "final.pt")])
    chained = load_matcher(str(tmp_path / "chain" / "final.pt")).state_dict()
    assert all(torch.equal(after[k], chained[k]) for k in after)
    # Bad files and other architectures are refused by name.
    cut = tmp_path / "cut.mgw"
    cut.write_bytes(exported.read_bytes()[:-64])
    with pytest.raises(SystemExit, match="truncated"):
        _train(tmp_path / "bad", 1, tmp_path, ["--init", str(cut)])
    from matchgs_train import train
    a = train.parse_args(["--out", str(tmp_path / "robot"), "--init", str(exported), "--align", "none"])
    with pytest.raises(SystemExit, match="is not --arch robot"):
        train.Trainer(a)


def test_overlap_weights_follow_how_squarely_the_warp_lands():
    # a shift of 2 px = a quarter cell: every coarse weight is (1 - 2 * (0.25 + 0.5 / 8))(1 - ...)
    # (the warped pixel is 8x+4, the cell centre 8x+3.5); fine residuals of a 0.25 px shift weigh 0.5
    wc = 128 // 8
    H = np.array([[1, 0, 2.0], [0, 1, 0.25], [0, 0, 1]])
    s = homography_sample(H)
    i, j, w = D.coarse_gt(s, with_overlap=True)
    assert (i == j).all()
    assert np.allclose(w, (1 - 2 * (2.5 / 8)) * (1 - 2 * (0.75 / 8)))
    row, col, resid, valid = D.fine_gt(s, i, j, wc)
    fw = D.overlap_weight(resid)
    assert np.allclose(fw[valid], 0.5)
    assert D.overlap_weight(np.array([[0.5, 0.0], [0.0, 0.0], [-0.3, 0.1]])).tolist() == pytest.approx([0, 1, 0.32])


def test_weighted_losses_are_weighted_means_of_the_positive_terms():
    from matchgs_train.losses import coarse_loss, fine_losses, focal_pos

    g = torch.Generator().manual_seed(0)
    sim = torch.randn(1, 12, 12, generator=g) * 3
    b, i, j = torch.zeros(4, dtype=torch.long), torch.arange(4), torch.tensor([3, 1, 7, 2])
    plain, _ = coarse_loss(sim, b, i, j)
    assert coarse_loss(sim, b, i, j, pos_weight=torch.full((4,), 0.3))[0] == pytest.approx(plain.item())
    pos = focal_pos(sim.log_softmax(2) + sim.log_softmax(1))[b, i, j]
    first = plain - pos.mean() + pos[0]  # the same negative term, only match 0's positive term
    assert coarse_loss(sim, b, i, j, pos_weight=torch.tensor([1.0, 0, 0, 0]))[0] == pytest.approx(first.item())
    assert first != pytest.approx(plain.item())
    logp = torch.randn(2, 64, 10, 10, generator=g).log_softmax(-1)
    row, col = torch.randint(0, 8, (2, 64), generator=g), torch.randint(0, 8, (2, 64), generator=g)
    resid, valid = torch.zeros(2, 64, 2), torch.ones(2, 64, dtype=torch.bool)
    m, l = torch.nonzero(valid, as_tuple=True)
    ex = torch.zeros(len(m), 2)
    s1 = fine_losses(logp, ex, row, col, resid, valid, m, l)[0]
    assert fine_losses(logp, ex, row, col, resid, valid, m, l, torch.full((2, 64), 0.5))[0] == pytest.approx(s1.item())
    w = torch.zeros(2, 64)
    w[1] = 1
    second = fine_losses(logp[1:], ex[64:], row[1:], col[1:], resid[1:], valid[1:], m[:64], l[:64])[0]
    assert fine_losses(logp, ex, row, col, resid, valid, m, l, w)[0] == pytest.approx(second.item())
    assert second != pytest.approx(s1.item())


def test_data_parallel_run_on_cpu_with_gloo(tmp_path):
    """The GPU recipe's data-parallel path (``torchrun``, gradients averaged over ranks) on two
    CPU processes with the gloo backend: it runs, rank 0 alone writes, and the weights moved."""
    import os
    import shutil
    import subprocess
    import sys

    torchrun = shutil.which("torchrun") or os.path.join(os.path.dirname(sys.executable), "torchrun")
    if not os.path.exists(torchrun):
        pytest.skip("no torchrun")
    arch = tmp_path / "tiny.json"
    arch.write_text(json.dumps(TINY))
    out = tmp_path / "ddp"
    env = dict(os.environ, OMP_NUM_THREADS="1",
               PYTHONPATH=os.path.join(os.path.dirname(__file__), "..") + os.pathsep + os.environ.get("PYTHONPATH", ""))
    cmd = [torchrun, "--standalone", "--nproc_per_node", "2", "-m", "matchgs_train.train", "--out", str(out),
           "--arch", str(arch), "--size", "128x96", "--steps", "3", "--coarse-steps", "1", "--align", "none",
           "--ckpt-every", "2", "--quiet", "--threads", "1", "--no-bf16", "--warmup", "1"]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    rows = (out / "log.csv").read_text().splitlines()
    assert [x.split(",")[0] for x in rows[1:]] == ["0", "1", "2"], rows
    final = torch.load(out / "final.pt", weights_only=False)
    assert final["step"] == 3
    _train(tmp_path / "single", 0, tmp_path)  # the same architecture's initial weights (seed 0)
    start = torch.load(tmp_path / "single" / "final.pt", weights_only=False)["model"]
    assert any(not torch.equal(start[k], final["model"][k]) for k in start if start[k].is_floating_point())
