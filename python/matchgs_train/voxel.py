"""Voxel embeddings from 3DGS Gaussian features (paper section III-C (2)), and the InfoNCE
patch-voxel alignment (III-C (3)).

The paper runs Point Transformer V3 over the pair's Gaussian point cloud. Here the encoder is a
CPU-friendly per-voxel PointNet pyramid (docs/research/eval-protocols.md section 4.3 (a)): a shared
point MLP over the 59-d features, max-pooled into the voxels of scales 1, 1/2, 1/4, 1/8 (the
generator's ``gaussian_voxels.npy``), one linear layer per scale; a query point reads its voxel
at every scale (zero where empty), and the voxel embedding head maps the concatenation to a unit
128-d vector. PTv3 is the documented substitute where a GPU and spconv are available: anything
that maps (points, features) to per-voxel features at the four scales fits ``VoxelEncoder``'s
place.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

SCALES = 4
_BIAS = 1 << 20  # keys: three 21-bit fields, indices offset so negatives stay ordered


def voxel_keys(ijk: torch.Tensor) -> torch.Tensor:
    ijk = ijk.long() + _BIAS
    return (ijk[..., 0] << 42) | (ijk[..., 1] << 21) | ijk[..., 2]


def point_inputs(features: np.ndarray, voxels0: np.ndarray, origin: np.ndarray, v: float) -> np.ndarray:
    """The encoder's 59-d inputs: the position as the offset inside its finest voxel (scenes have
    no common frame), opacity, SH as stored, log of the normalised scale, the unit quaternion."""
    f = np.asarray(features, np.float32)
    off = (f[:, 0:3] - origin[None].astype(np.float32)) / v - (voxels0.astype(np.float32) + 0.5)
    logs = np.log(np.maximum(f[:, 52:55], 1e-8)) / 5.0
    return np.concatenate([off, f[:, 3:4], f[:, 4:52], logs, f[:, 55:59]], 1).astype(np.float32)


class VoxelEncoder(nn.Module):
    def __init__(self, in_dim: int = 59, width: int = 64, out_dim: int = 128):
        super().__init__()
        self.point = nn.Sequential(nn.Linear(in_dim, width), nn.ReLU(), nn.Linear(width, width), nn.ReLU())
        self.scale = nn.ModuleList([nn.Linear(width, width) for _ in range(SCALES)])
        self.head = nn.Sequential(nn.Linear(width * SCALES, 128), nn.ReLU(), nn.Linear(128, out_dim))

    def forward(self, inputs: torch.Tensor, voxels: torch.Tensor, queries: torch.Tensor) -> torch.Tensor:
        """inputs [P, 59]; voxels [P, 4, 3] integer indices per scale; queries [N, 4, 3]: the
        voxel indices of the query points. Returns [N, out_dim], L2-normalised."""
        h = self.point(inputs)
        parts = []
        for s in range(SCALES):
            keys = voxel_keys(voxels[:, s])
            uniq, inv = torch.unique(keys, return_inverse=True)
            pooled = h.new_zeros(len(uniq), h.shape[1])
            pooled = pooled.scatter_reduce(0, inv[:, None].expand_as(h), h, "amax", include_self=False)
            pooled = F.relu(self.scale[s](pooled))
            q = voxel_keys(queries[:, s])
            pos = torch.searchsorted(uniq, q).clamp(max=len(uniq) - 1)
            hit = (uniq[pos] == q)[:, None]
            parts.append(torch.where(hit, pooled[pos], torch.zeros_like(pooled[pos])))
        return F.normalize(self.head(torch.cat(parts, 1)), dim=1)


def snap_to_gaussians(g: dict, points: np.ndarray) -> np.ndarray:
    """Voxel indices [N, 4, 3] of the pair's Gaussian nearest to each world point: the voxel a
    patch projects to. (Voxelising the back-projected point itself misses its surface's voxel
    whenever the point falls just across a voxel face, e.g. below a floor at the scene's lower
    bound, where every Gaussian sits exactly on the face.)"""
    idx = np.asarray(g["index"], np.int64)
    pos = torch.from_numpy(np.asarray(g["features"][idx, 0:3], np.float64))
    nearest = torch.cdist(torch.from_numpy(points), pos).argmin(1).numpy()
    return np.asarray(g["voxels"][idx[nearest]], np.int64)


def select_gaussians(g: dict, queries: np.ndarray, cap: int, rng: np.random.Generator):
    """The pair's Gaussians inside the coarsest voxels of the queries (so every finer voxel a
    query reads is complete), at most ``cap`` of them (random subset)."""
    idx = np.asarray(g["index"], np.int64)
    vox = np.asarray(g["voxels"][idx])  # [K, 4, 3]
    coarse = voxel_keys(torch.from_numpy(vox[:, SCALES - 1])).numpy()
    want = voxel_keys(torch.from_numpy(queries[:, SCALES - 1])).numpy()
    keep = np.isin(coarse, want)
    idx, vox = idx[keep], vox[keep]
    if len(idx) > cap:
        pick = np.sort(rng.choice(len(idx), cap, replace=False))
        idx, vox = idx[pick], vox[pick]
    feats = point_inputs(np.asarray(g["features"][idx]), vox[:, 0], g["origin"], g["voxel_size"])
    return feats, vox


def info_nce(v: torch.Tensor, qa: torch.Tensor, qb: torch.Tensor, group: torch.Tensor, tau: float):
    """Paper III-C (3). Rows i of v, qa, qb are one correspondence (voxel anchor, patch in A,
    patch in B). Every embedding is an anchor; its two partners are its positives; Z is every
    embedding of the same ``group`` (the scene for intra-scene negatives, one group for the batch
    for cross-scene negatives) except itself. Returns (L_voxel, L_patch)."""
    N = v.shape[0]
    with torch.autocast(device_type=v.device.type, enabled=False):  # similarities in f32
        E = torch.cat([v, qa, qb], 0).float()
        sim = E @ E.t() / tau
    g = group.repeat(3)
    allowed = (g[:, None] == g[None, :]) & ~torch.eye(3 * N, dtype=torch.bool, device=E.device)
    ids = torch.arange(N, device=E.device).repeat(3)
    pos = (ids[:, None] == ids[None, :]) & allowed
    sim = sim.masked_fill(~allowed, float("-inf"))
    denom = torch.logsumexp(sim, 1)
    num = torch.logsumexp(sim.masked_fill(~pos, float("-inf")), 1)
    loss = denom - num
    return loss[:N].mean(), loss[N:].mean()
