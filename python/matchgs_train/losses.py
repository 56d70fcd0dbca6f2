"""The matching losses (LoFTR / EfficientLoFTR style, computed in log space).

* coarse: focal loss on the dual-softmax confidence, alpha 0.25, gamma 2, at the ground-truth
  matches plus the focal negative term over every other entry (weights ``pos_w``, ``neg_w``);
* fine stage 1: focal loss on the 8x8 -> inner 8x8 window dual softmax at the ground-truth pixels;
* optionally (``train --overlap-weight``, as upstream's EfficientLoFTR recipe) the coarse and
  stage-1 positive terms weighted by how squarely the warp lands on its target;
* fine stage 2: L2 between the 3x3 soft-argmax expectation and the sub-pixel ground truth.
"""
from __future__ import annotations

import torch

ALPHA, GAMMA = 0.25, 2.0


def focal_pos(logp: torch.Tensor) -> torch.Tensor:
    p = logp.exp()
    return -(ALPHA * (1 - p).pow(GAMMA) * logp)


def weighted_mean(x: torch.Tensor, w: torch.Tensor = None) -> torch.Tensor:
    """The mean of ``x``, or its ``w``-weighted mean. Upstream multiplies the terms by their overlap
    weights and takes the plain mean, which also scales those losses down about 4x against the
    others; the weighted mean keeps ``--fine-w`` and the coarse balance meaning what they did."""
    return x.mean() if w is None else (x * w).sum() / w.sum().clamp(min=1e-6)


def coarse_loss(sim: torch.Tensor, b: torch.Tensor, i: torch.Tensor, j: torch.Tensor,
                neg_w: float = 1.0, pos_weight: torch.Tensor = None):
    """sim [B, L, S] (similarity / temperature); ground truth (b, i, j), optionally weighted per
    match (``pos_weight`` [M], upstream's overlap weight; see :func:`weighted_mean`). Returns
    the loss and the share of ground-truth rows whose dual-softmax argmax is the ground-truth
    column."""
    sim = sim.float()
    logp = sim.log_softmax(2) + sim.log_softmax(1)
    pos = weighted_mean(focal_pos(logp[b, i, j]), pos_weight)
    p = logp.exp()
    neg_all = -(ALPHA * p.pow(GAMMA) * torch.log1p(-p.clamp(max=1 - 1e-6)))
    neg = (neg_all.sum() - neg_all[b, i, j].sum()) / max(neg_all.numel() - len(b), 1)
    with torch.no_grad():
        acc = (logp[b, i].argmax(-1) == j).float().mean()
    return pos + neg_w * neg, acc


def fine_losses(logp_f: torch.Tensor, expec: torch.Tensor, row: torch.Tensor, col: torch.Tensor,
                resid: torch.Tensor, valid: torch.Tensor, m_sel: torch.Tensor, l_sel: torch.Tensor,
                pos_weight: torch.Tensor = None):
    """logp_f [M, 64, 10, 10] stage-1 log dual softmax; (row, col, resid, valid) [M, 64] ground
    truth per window-0 pixel; ``expec`` [K, 2] the stage-2 expectation at the ground-truth pixels
    (m_sel, l_sel) (the valid ones); ``pos_weight`` [M, 64] optional weights of the stage-1
    terms (upstream's ``FINE_OVERLAP_WEIGHT``). Returns (stage-1 loss, stage-2 loss, stage-1
    accuracy)."""
    M = logp_f.shape[0]
    inner = logp_f[:, :, 1:-1, 1:-1].reshape(M, 64, 64)
    target = row * 8 + col
    m, l = torch.nonzero(valid, as_tuple=True)
    s1 = weighted_mean(focal_pos(inner[m, l, target[m, l]]), None if pos_weight is None else pos_weight[m, l])
    with torch.no_grad():
        acc = (inner[m, l].argmax(-1) == target[m, l]).float().mean()
    s2 = ((expec - resid[m_sel, l_sel]) ** 2).sum(-1).mean()
    return s1, s2, acc


def loftr_fine_loss(expec_f: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor, correct_thr: float = 1.0):
    """Upstream LoFTR's ``_compute_fine_loss_l2_std``: the squared error of the expectation
    ``expec_f`` [M, 3] ((x, y) normalised to the window, std) against ``gt`` [M, 2], over the
    matches with ``valid`` and ``|gt|_inf < correct_thr``, each weighted by its inverse std
    relative to the mean inverse std (detached). Returns (loss, share of those matches whose
    expectation is within a tenth of the window radius)."""
    correct = valid & (gt.abs().amax(-1) < correct_thr)
    inverse_std = 1.0 / expec_f[:, 2].clamp(min=1e-10)
    weight = (inverse_std / inverse_std.mean()).detach()
    if not bool(correct.any()):  # upstream: a virtual zero loss keeps the graph
        return (expec_f[:1, :2] * 0.0).sum(), torch.zeros((), device=expec_f.device)
    err = ((gt[correct] - expec_f[correct, :2]) ** 2).sum(-1)
    with torch.no_grad():
        acc = (err.sqrt() < 0.1).float().mean()
    return (err * weight[correct]).mean(), acc
