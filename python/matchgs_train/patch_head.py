"""The MatchGS patch-embedding head (our definition, docs/architecture.md section 2) and the joint coarse
similarity, as PyTorch modules. This file is the parity reference for the Rust head.

Head, on the coarse transformer output F [N, C, H, W] (C = d_model):

    F'  = W_t F + b_t                        per cell, nn.Linear(C, d2 + d3)     "transform"
          (channels [0, d2) are the "2D" part, [d2, d2 + d3) the reserved "3D" part)
    E   = LeakyReLU_0.01(conv3x3(F') + b_c)  nn.Conv2d(d2 + d3, E, 3, padding=1)  "conv" (zero pad)
    q   = W_2 E + b_2                        per cell, nn.Linear(E, Q)            "proj"
    q   = q / max(||q||_2, 1e-12)            over channels (F.normalize)

State-dict keys (the head registered as ``patch_head`` on the model):

    patch_head.transform.weight [d2+d3, C]     patch_head.transform.bias [d2+d3]
    patch_head.conv.weight      [E, d2+d3, 3, 3]  patch_head.conv.bias  [E]
    patch_head.proj.weight      [Q, E]         patch_head.proj.bias      [Q]
    patch_head.lambda           [1]

Joint coarse similarity (f = F flattened to [N, L, C], q flattened to [N, L, Q]):

    S = ( (f0 / sqrt(C)) @ (f1 / sqrt(C))^T  +  (lam * lam) * (q0 @ q1^T) ) / dsmax_temperature

then upstream coarse-matching semantics unchanged (dual softmax in "full" mode, raw S in "opt"
mode, ``conf > thr`` strictly, border removal, mutual nearest neighbour, ascending i): the code
below feeds S to upstream ``CoarseMatching.get_coarse_match``. With no head (plain ELoFTR)
lam = 0 and this is upstream exactly. The fine stage always uses the plain F.
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F
from einops import rearrange

from efficientloftr_inference.loftr.utils.coarse_matching import CoarseMatching


class PatchEmbeddingHead(nn.Module):
    def __init__(self, d_model: int, d2: int = 128, d3: int = 64, embed_dim: int = 128,
                 out_dim: int = 128, lam: float = 0.0):
        super().__init__()
        self.d_model, self.d2, self.d3, self.embed_dim, self.out_dim = d_model, d2, d3, embed_dim, out_dim
        self.transform = nn.Linear(d_model, d2 + d3, bias=True)
        self.conv = nn.Conv2d(d2 + d3, embed_dim, kernel_size=3, padding=1, bias=True)
        self.act = nn.LeakyReLU(0.01)
        self.proj = nn.Linear(embed_dim, out_dim, bias=True)
        # `lambda` is a Python keyword: register by name, read with getattr(self, "lambda").
        self.register_parameter("lambda", nn.Parameter(torch.tensor([float(lam)], dtype=torch.float32)))

    @property
    def lam(self) -> torch.Tensor:
        return getattr(self, "lambda")

    def transformed(self, feat: torch.Tensor) -> torch.Tensor:
        """F' [N, d2+d3, H, W] from F [N, C, H, W] (the map the training crops read)."""
        return self.transform(feat.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        """q [N, Q, H, W], L2-normalised over channels, from F [N, C, H, W]."""
        x = self.act(self.conv(self.transformed(feat)))
        x = self.proj(x.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)
        return F.normalize(x, p=2.0, dim=1, eps=1e-12)


class MatchGSHeadWrapper(nn.Module):
    """Holds the head as attribute ``patch_head`` so its keys read ``patch_head.*``."""

    def __init__(self, head: PatchEmbeddingHead):
        super().__init__()
        self.patch_head = head


def joint_similarity(feat_c0: torch.Tensor, feat_c1: torch.Tensor, q0: torch.Tensor | None,
                     q1: torch.Tensor | None, lam: torch.Tensor | float | None,
                     temperature: float) -> torch.Tensor:
    """S [N, L, S] from f [N, L, C] and q [N, L, Q] (q None or lam None: plain upstream S)."""
    C = feat_c0.shape[-1]
    f0, f1 = feat_c0 / C ** .5, feat_c1 / C ** .5
    sim = torch.einsum("nlc,nsc->nls", f0, f1)
    if q0 is not None and lam is not None:
        lam2 = lam * lam
        sim = sim + lam2 * torch.einsum("nlq,nsq->nls", q0, q1)
    return sim / temperature


class HeadCoarseMatching(CoarseMatching):
    """Upstream CoarseMatching with the joint similarity. Drop-in for ``LoFTR.coarse_matching``;
    the head is referenced, not registered (its keys stay ``patch_head.*`` on the LoFTR)."""

    def __init__(self, config, head: PatchEmbeddingHead):
        super().__init__(config)
        self._head = [head]

    @property
    def head(self) -> PatchEmbeddingHead:
        return self._head[0]

    def forward(self, feat_c0, feat_c1, data, mask_c0=None, mask_c1=None):
        if mask_c0 is not None or mask_c1 is not None:
            raise ValueError("padding masks are not supported with the patch head (match unpadded images)")
        head = self.head
        q0 = head(rearrange(feat_c0, "n (h w) c -> n c h w", h=data["hw0_c"][0], w=data["hw0_c"][1]))
        q1 = head(rearrange(feat_c1, "n (h w) c -> n c h w", h=data["hw1_c"][0], w=data["hw1_c"][1]))
        q0 = rearrange(q0, "n c h w -> n (h w) c")
        q1 = rearrange(q1, "n c h w -> n (h w) c")
        data.update({"q0": q0, "q1": q1})
        # Same as upstream: einsum in f32, then (in full mode) the dual softmax.
        with torch.autocast(enabled=False, device_type="cuda"):
            sim_matrix = joint_similarity(feat_c0, feat_c1, q0, q1, head.lam, self.temperature)
        if self.skip_softmax:
            conf = sim_matrix
        else:
            conf = F.softmax(sim_matrix, 1) * F.softmax(sim_matrix, 2)
        data.update({"conf_matrix": conf})
        data.update(**self.get_coarse_match(conf, data))


def attach_head(model: nn.Module, head: PatchEmbeddingHead) -> nn.Module:
    """Register ``head`` as ``model.patch_head`` and route coarse matching through the joint
    similarity (upstream LoFTR.forward is unchanged: it calls ``self.coarse_matching``)."""
    model.patch_head = head
    old = model.coarse_matching
    new = HeadCoarseMatching(old.config, head)
    # keep any per-mode overrides (thr, skip_softmax, ...) of the module being replaced
    for k in ("thr", "border_rm", "temperature", "skip_softmax", "fp16matmul"):
        setattr(new, k, getattr(old, k))
    new.train(old.training)  # a fresh module starts in train mode; keep the model's mode
    head.train(model.training)
    model.coarse_matching = new
    return model
