"""The matcher we train: upstream EfficientLoFTR modules (``efficientloftr_inference``, unmodified)
in a small architecture, with the MatchGS patch-embedding head (``patch_head.py``).

The architecture is a plain dict (stored in every checkpoint), so a user can train any size the
Rust side reads (docs/architecture.md section 2): RepVGG blocks per stage, widths, heads, layer order.
"""
from __future__ import annotations

import copy
from typing import Dict

import torch
import torch.nn as nn

from efficientloftr_inference import LoFTR, full_config, reparameter
from efficientloftr_inference.loftr.utils.fine_matching import FineMatching
from kornia.utils.grid import create_meshgrid

from .patch_head import PatchEmbeddingHead, attach_head
from .reference.model import _backbone_builder

# The default model ("robot"): 32/64/128 widths, 1+1+2+3 RepVGG blocks, d_model 128 with 4 heads
# of 32, two self/cross pairs. 1.45 M matcher parameters (+0.2 M head), 75 GFLOP at 640x480.
# ``fine_centred``: the stage-2 3x3 window is centred on the stage-1 pixel (the ``.mgw`` key
# ``fine.centred_window``). Upstream's window sits one pixel up-left of it, where the shared
# features cannot express the sub-pixel target, so its stage 2 does not learn (models/README.md).
# ``fine_mutual_pick``: stage 1 keeps only a mutual-nearest-neighbour pixel pair off the window's
# ring (``MutualFineMatching``; the ``.mgw`` key ``fine.mutual_pick``); inference only, training
# is unchanged.
# ``backbone_deploy`` (set by ``train --init FILE.mgw``): the RepVGG blocks are built fused (one
# 3x3 convolution each), as a ``.mgw`` stores them.
ROBOT = dict(num_blocks=[1, 2, 3], block_dims=[32, 64, 128], nhead=4,
             layer_names=["self", "cross"] * 2, npe=[832, 832, 832, 832],
             head=dict(d2=128, d3=64, embed_dim=128, out_dim=128, lam=0.5), fine_centred=True,
             fine_mutual_pick=True)

# The output frame of the models trained here. Upstream's fine-window arithmetic puts its raw
# outputs (``mkpts0_f``, ``mkpts1_f``) at "pixel index - 3.5"; our supervision (``data.fine_gt``)
# labels window pixel l with its own pixel, so raw + 3.5 is the pixel position (OpenCV
# convention). The export records it in the .mgw (``output.offset``), so every interface of the
# Rust matcher reports pixel positions; ``inference_model`` carries it for the PyTorch side.
OUTPUT_OFFSET = 3.5

def make_config(arch: dict) -> dict:
    cfg = full_config()
    cfg["backbone"]["block_dims"] = list(arch["block_dims"])
    cfg["coarse"]["d_model"] = arch["block_dims"][2]
    cfg["coarse"]["d_ffn"] = arch["block_dims"][2]
    cfg["coarse"]["nhead"] = arch["nhead"]
    cfg["coarse"]["layer_names"] = list(arch["layer_names"])
    cfg["coarse"]["npe"] = list(arch["npe"])
    cfg["match_fine"]["local_regress_temperature"] = float(arch.get("regress_temperature", 10.0))
    return cfg


class Matcher(nn.Module):
    """An upstream ``LoFTR`` (training form) plus the optional patch head, as one module so that
    one state dict, one optimizer and one checkpoint hold everything."""

    def __init__(self, arch: dict):
        super().__init__()
        self.arch = copy.deepcopy(arch)
        with _backbone_builder(arch["num_blocks"], arch["block_dims"]):
            self.loftr = LoFTR(config=make_config(arch))
        h = arch.get("head")
        self.head = (PatchEmbeddingHead(arch["block_dims"][2], h["d2"], h["d3"], h["embed_dim"],
                                        h["out_dim"], h["lam"]) if h else None)
        cfg = self.loftr.config
        self.temperature = cfg["match_coarse"]["dsmax_temperature"]
        self.local_temperature = cfg["match_fine"]["local_regress_temperature"]
        self.slicedim = cfg["match_fine"]["local_regress_slicedim"]
        self.W = cfg["fine_window_size"]
        self.centred = bool(arch.get("fine_centred", False))
        self.mutual_pick = bool(arch.get("fine_mutual_pick", False))
        if arch.get("backbone_deploy"):  # started from a .mgw, which holds the fused convolutions
            reparameter(self.loftr)  # fuses the RepVGG blocks only; the fine FPN keeps its BatchNorms

    # ----------------------------------------------------------------------------------------
    def coarse(self, image0: torch.Tensor, image1: torch.Tensor) -> dict:
        """Backbone + coarse transformer (+ head) of a batch of same-size pairs [B,1,H,W]:
        ``f0, f1`` [B, L, C] transformer features; ``q0, q1`` [B, L, Q] patch embeddings (or
        None); ``sim`` [B, L, L] the (joint) similarity / temperature, exactly as the inference
        path computes it; the fine-FPN inputs."""
        B = image0.shape[0]
        m = self.loftr
        out = m.backbone(torch.cat([image0, image1], 0))
        feat_c = out["feats_c"]
        hc, wc = feat_c.shape[2:]
        c0, c1 = feat_c.split(B)
        c0, c1 = m.loftr_coarse(c0, c1, None, None)
        C = c0.shape[1]
        f0 = c0.flatten(2).transpose(1, 2)
        f1 = c1.flatten(2).transpose(1, 2)
        q0 = q1 = None
        if self.head is not None:
            q0 = self.head(c0).flatten(2).transpose(1, 2)
            q1 = self.head(c1).flatten(2).transpose(1, 2)
        with torch.autocast(device_type=f0.device.type, enabled=False):  # logits in f32
            f0, f1 = f0.float(), f1.float()
            sim = torch.einsum("nlc,nsc->nls", f0 / C ** .5, f1 / C ** .5)
            if self.head is not None:
                q0, q1 = q0.float(), q1.float()
                lam = self.head.lam.float()
                sim = sim + (lam * lam) * torch.einsum("nlq,nsq->nls", q0, q1)
            sim = sim / self.temperature
        return dict(f0=f0, f1=f1, q0=q0, q1=q1, sim=sim, hw_c=(hc, wc), feats_x2=out["feats_x2"],
                    feats_x1=out["feats_x1"], B=B)

    def fine_windows(self, co: dict, b_ids: torch.Tensor, i_ids: torch.Tensor,
                     j_ids: torch.Tensor):
        """Fine features of the windows at coarse matches (b, i, j), as upstream
        ``FinePreprocess.forward`` crops them: [M, W*W, Cf] and [M, (W+2)^2, Cf]."""
        m = self.loftr
        hc, wc = co["hw_c"]
        C = co["f0"].shape[-1]
        feat_c = torch.cat([co["f0"], co["f1"]], 0) / C ** .5
        feat_c = feat_c.transpose(1, 2).reshape(-1, C, hc, wc)
        x1 = m.fine_preprocess.inter_fpn(feat_c, co["feats_x2"], co["feats_x1"], 8)
        ff0, ff1 = torch.chunk(x1, 2, dim=0)
        W = self.W
        u0 = nn.functional.unfold(ff0, kernel_size=(W, W), stride=8, padding=0)
        u0 = u0.reshape(ff0.shape[0], -1, W * W, u0.shape[-1]).permute(0, 3, 2, 1)
        u1 = nn.functional.unfold(ff1, kernel_size=(W + 2, W + 2), stride=8, padding=1)
        u1 = u1.reshape(ff1.shape[0], -1, (W + 2) ** 2, u1.shape[-1]).permute(0, 3, 2, 1)
        return u0[b_ids, i_ids], u1[b_ids, j_ids]

    def fine_scores(self, w0: torch.Tensor, w1: torch.Tensor):
        """Upstream ``FineMatching`` maths: stage-1 log dual-softmax [M, WW, W+2, W+2] and the
        stage-2 similarity [M, WW, W+2, W+2]."""
        M, WW, Cf = w0.shape
        W = self.W
        s = self.slicedim
        with torch.autocast(device_type=w0.device.type, enabled=False):
            w0, w1 = w0.float(), w1.float()
            a0, a1 = w0[..., :-s] / Cf ** .5, w1[..., :-s] / Cf ** .5
            conf = torch.einsum("mlc,mrc->mlr", a0, a1)
            logp = conf.log_softmax(1) + conf.log_softmax(2)
            ff = torch.einsum("mlc,mrc->mlr", w0[..., -s:], w1[..., -s:] / s ** .5)
        return logp.reshape(M, WW, W + 2, W + 2), ff.reshape(M, WW, W + 2, W + 2)

    def expectation(self, ff: torch.Tensor, m: torch.Tensor, l: torch.Tensor, r: torch.Tensor,
                    c: torch.Tensor):
        """Stage-2 3x3 soft-argmax E (x, y) of match m at window-0 pixel l and inner window-1
        pixel (r, c). Upstream's indexing puts the 3x3 at 10x10 position (r, c), one pixel up-left
        of the inner pixel, with -1 wrapping to the far edge; a ``fine_centred`` model puts it at
        (r + 1, c + 1), around the inner pixel."""
        M = m.shape[0]
        if self.centred:
            r, c = r + 1, c + 1
        d = torch.tensor([-1, 0, 1], device=ff.device)
        rr = (r[:, None, None] + d[None, :, None]).expand(-1, 3, 3)
        cc = (c[:, None, None] + d[None, None, :]).expand(-1, 3, 3)
        mm = m[:, None, None].expand(-1, 3, 3)
        ll = l[:, None, None].expand(-1, 3, 3)
        patch = ff[mm, ll, rr, cc].reshape(M, 9)
        h = (patch / self.local_temperature).softmax(-1).reshape(M, 3, 3)
        ex = (h * d[None, None, :].to(h.dtype)).sum((1, 2))
        ey = (h * d[None, :, None].to(h.dtype)).sum((1, 2))
        return torch.stack([ex, ey], -1)

    # ----------------------------------------------------------------------------------------
    def inference_model(self) -> nn.Module:
        """A deploy-form upstream LoFTR with the head attached: what ``matchgs convert`` fuses
        and what ``LoFTR.forward`` runs (eval mode, f32). Its ``output_offset`` attribute is
        :data:`OUTPUT_OFFSET` (``matchers.TorchMatcher`` adds it)."""
        m = copy.deepcopy(self.loftr).float().eval()
        m.output_offset = OUTPUT_OFFSET
        reparameter(m)
        if self.mutual_pick:
            m.fine_matching = MutualFineMatching(m.fine_matching.config)
        if self.centred:
            m.fine_matching = CentredFineMatching(m.fine_matching)
        if self.head is not None:
            attach_head(m, copy.deepcopy(self.head).float().eval())
        return m.eval()

    def export_state_dict(self) -> Dict[str, torch.Tensor]:
        """Training-form upstream keys plus ``patch_head.*`` (what ``matchgs convert`` reads)."""
        out = {}
        for k, t in self.loftr.state_dict().items():
            if not k.endswith("num_batches_tracked"):
                out[k] = t.detach().float().contiguous().clone()
        if self.head is not None:
            for k, t in self.head.state_dict().items():
                out["patch_head." + k] = t.detach().float().contiguous().clone()
        return out


class CentredFineMatching(nn.Module):
    """Upstream ``FineMatching`` with the stage-2 3x3 centred on the stage-1 pixel. Upstream reads
    the 10x10 window of image 1 at (r + d, c + d) for inner pixel (r, c); rolling the regression
    channels by one pixel up-left (new[a] = old[(a + 1) mod 10]) makes that read (r + 1 + d,
    c + 1 + d), the wrapped -1 included. Stage 1 uses the other channels and is unchanged."""

    def __init__(self, inner: nn.Module):
        super().__init__()
        self.inner = inner

    def forward(self, feat_0, feat_1, data):
        M, N, C = feat_1.shape
        side, s = int(round(N ** 0.5)), self.inner.local_regress_slicedim
        ff = feat_1[..., -s:].reshape(M, side, side, s).roll((-1, -1), (1, 2)).reshape(M, N, s)
        return self.inner(feat_0, torch.cat([feat_1[..., :-s], ff], -1), data)


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def build_matcher(arch: dict) -> nn.Module:
    """The trainer's model of an architecture dict: :class:`Matcher` (EfficientLoFTR), or
    ``loftr_model.LoftrMatcher`` for a ``kind: "loftr"`` architecture (MatchGS_LoFTR)."""
    if arch.get("kind", "eloftr") == "loftr":
        from .loftr_model import LoftrMatcher
        return LoftrMatcher(arch)
    if arch.get("kind", "eloftr") != "eloftr":
        raise ValueError(f"architecture kind {arch['kind']!r}: eloftr or loftr")
    return Matcher(arch)


def load_matcher(path: str) -> nn.Module:
    """The model stored in a trainer checkpoint (``train.py``) or an exported ``.pt``: a
    :class:`Matcher`, or a ``LoftrMatcher`` for a LoFTR run."""
    ck = torch.load(path, map_location="cpu", weights_only=False)
    m = build_matcher(ck["arch"])
    m.load_state_dict(ck["model"])
    return m.eval()


def load_mgw_weights(model: Matcher, path: str) -> None:
    """Copy the tensors of a ``.mgw`` into ``model`` (built with ``backbone_deploy``): every
    parameter and BatchNorm statistic must be in the file with its shape, and every tensor of the
    file must be used; int8 and f16 tensors arrive dequantised."""
    from .mgw import read_mgw

    _, tensors = read_mgw(path)
    own = {("patch_head." + k[len("head."):] if k.startswith("head.") else k[len("loftr."):]): v
           for k, v in model.state_dict().items() if not k.endswith("num_batches_tracked")}
    missing = sorted(set(own) - set(tensors))
    unused = sorted(set(tensors) - set(own))
    if missing or unused:
        raise ValueError(f"{path}: does not fit the architecture: missing {missing[:6]}, unused {unused[:6]}")
    with torch.no_grad():
        for k, v in own.items():
            t = tensors[k]
            if tuple(t.shape) != tuple(v.shape):
                raise ValueError(f"{path}: {k} has shape {list(t.shape)}, the architecture wants {list(v.shape)}")
            v.copy_(torch.from_numpy(t))


def load_for_inference(path: str) -> nn.Module:
    """Upstream LoFTR (deploy form, eval, head attached) from a trainer checkpoint."""
    return load_matcher(path).inference_model()


class MutualFineMatching(FineMatching):
    """Upstream ``FineMatching`` with the mutual stage-1 pick of ``fine.mutual_pick`` (the Rust
    ``fine_matching`` module says why): in the dual-softmax matrix P [M, 64, 10x10], image-0
    pixels whose row's first argmax lies on the ring are left out; the joint first argmax over the
    rest and the inner pixels gives l; the image-1 pixel becomes l's first argmax in the stage-1
    similarity over the inner pixels; the match is kept only if l is in turn that pixel's first
    argmax over the image-0 pixels (and some l was left). Stage 2 is upstream's; the dropped
    matches leave every per-match entry of ``data``."""

    PER_MATCH = ("b_ids", "i_ids", "j_ids", "mconf", "mkpts0_c", "mkpts1_c", "mkpts0_f", "mkpts1_f", "m_bids")

    def forward(self, feat_0, feat_1, data):
        M, WW, C = feat_0.shape
        s = self.local_regress_slicedim
        self._sim = torch.einsum("mlc,mrc->mlr", feat_0[..., :-s] / C ** .5, feat_1[..., :-s] / C ** .5)
        self._keep = None
        super().forward(feat_0, feat_1, data)
        if self._keep is not None and M:
            keep = self._keep
            for k in self.PER_MATCH:
                v = data.get(k)
                if torch.is_tensor(v) and v.shape[:1] == keep.shape:
                    data[k] = v[keep]

    @torch.no_grad()
    def get_fine_ds_match(self, conf_matrix, data):
        sim = self._sim[:len(data["mconf"])]
        M, WW, N1 = sim.shape
        W, side = self.W, int(round(N1 ** 0.5))
        P = sim.softmax(1) * sim.softmax(2)
        r = torch.arange(N1, device=sim.device)
        ring = (r // side == 0) | (r % side == 0) | (r // side == side - 1) | (r % side == side - 1)
        skip = ring[P.argmax(-1)]  # [M, WW]
        inner = P.reshape(M, WW, side, side)[..., 1:-1, 1:-1].reshape(M, WW, WW)
        inner = inner.masked_fill(skip[..., None], -1.0)
        val, idx = inner.reshape(M, -1).max(-1)
        idx_l = idx // WW
        m = torch.arange(M, device=sim.device)
        sim_in = sim.reshape(M, WW, side, side)[..., 1:-1, 1:-1].reshape(M, WW, WW)
        idx_r = sim_in[m, idx_l].argmax(-1)
        self._keep = (val >= 0) & (sim_in[m, :, idx_r].argmax(-1) == idx_l)
        # upstream's bookkeeping for the picked (l, r), scale 1 (one image pair, no resizing)
        data.update({"idx_l": idx_l[:, None], "idx_r": idx_r[:, None]})
        grid = create_meshgrid(W, W, False, sim.device).reshape(1, -1, 2)[0] - W // 2 + 0.5
        data.update({"mkpts0_c": data["mkpts0_c"] + grid[idx_l] * self.scale,
                     "mkpts1_c": data["mkpts1_c"] + grid[idx_r] * self.scale})
