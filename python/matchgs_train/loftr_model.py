"""MatchGS_LoFTR: the original LoFTR (kornia's ``kornia.feature.loftr`` modules, unmodified: the
zju3dv layout, which ``matchgs convert`` reads) trained by ``train --arch loftr`` with our data,
losses and patch-voxel alignment.

* Network: ResNet-FPN 8/2, sine position encoding (``temp_bug_fix`` on: the intended
  frequencies), linear-attention coarse transformer, dual-softmax coarse matching, 5x5 windows
  at 1/2 with the coarse feature concatenated (``down_proj``, ``merge_feat``), fine transformer,
  expectation over the 5x5 heatmap and its std (upstream ``FineMatching``).
* The MatchGS patch head (``patch_head.PatchEmbeddingHead``) reads LoFTR's coarse transformer
  output, as in EfficientLoFTR, but here it is a **training-time module only**: the Rust LoFTR
  (``core/src/loftr``) computes the plain dual softmax, and its config refuses a head
  (``weights-format`` ``ModelConfig::validate``: "LoFTR: no RoPE and no patch head"). So the
  coarse loss is taken on the plain similarity (what the exported model computes), the head's
  embeddings enter only the patch-voxel InfoNCE, whose gradient shapes the coarse features
  through the head, and the export leaves the head out (``export_state_dict``).
* Output frame: kornia's, the pixel frame (``mkpts0_f`` = 8 * cell, the centre of the 1/2-res
  window); ``data.loftr_fine_gt`` supervises in that frame, so the ``.mgw`` records
  ``output.offset`` 0 (:data:`LOFTR_OUTPUT_OFFSET`).

The architecture is a dict (``kind: "loftr"``) stored in every checkpoint: :data:`LOFTR`
(upstream's ``outdoor_ds`` sizes) and :data:`LOFTR_TINY` (the tests' size).
"""
from __future__ import annotations

import copy
import math
from typing import Dict

import torch
import torch.nn as nn
from kornia.feature.loftr import LoFTR
from kornia.feature.loftr.loftr import default_cfg
from kornia.utils.grid import create_meshgrid

from .patch_head import PatchEmbeddingHead

# ``block_dims`` = kornia's resnetfpn block_dims (the 1/2, 1/4, 1/8 widths): the coarse
# transformer width is block_dims[2], the fine one block_dims[0] (the Rust side's
# ``backbone.width.3`` and ``backbone.width.1``).
LOFTR = dict(kind="loftr", initial_dim=128, block_dims=[128, 196, 256], nhead=8, layer_names=["self", "cross"] * 4,
             fine_nhead=8, fine_layer_names=["self", "cross"], fine_window=5, temp_bug_fix=True,
             head=dict(d2=128, d3=64, embed_dim=128, out_dim=128))
LOFTR_TINY = dict(kind="loftr", initial_dim=16, block_dims=[16, 24, 32], nhead=4, layer_names=["self", "cross"],
                  fine_nhead=2, fine_layer_names=["self", "cross"], fine_window=5, temp_bug_fix=True,
                  head=dict(d2=16, d3=8, embed_dim=16, out_dim=16))

LOFTR_OUTPUT_OFFSET = 0.0
THRESHOLD, BORDER_RM, DSMAX_TEMPERATURE = 0.2, 2, 0.1


def is_loftr(arch: dict) -> bool:
    return arch.get("kind") == "loftr"


def make_config(arch: dict) -> dict:
    cfg = copy.deepcopy(default_cfg)
    bd = list(arch["block_dims"])
    cfg["resnetfpn"] = {"initial_dim": int(arch["initial_dim"]), "block_dims": bd}
    cfg["fine_window_size"] = int(arch.get("fine_window", 5))
    cfg["coarse"].update(d_model=bd[2], d_ffn=bd[2], nhead=int(arch["nhead"]), layer_names=list(arch["layer_names"]),
                         temp_bug_fix=bool(arch.get("temp_bug_fix", True)))
    cfg["fine"].update(d_model=bd[0], d_ffn=bd[0], nhead=int(arch["fine_nhead"]),
                       layer_names=list(arch["fine_layer_names"]))
    cfg["match_coarse"].update(thr=THRESHOLD, border_rm=BORDER_RM, dsmax_temperature=DSMAX_TEMPERATURE)
    return cfg


class LoftrMatcher(nn.Module):
    """kornia's ``LoFTR`` (training form, BatchNorms unfolded) plus the training-time patch head,
    one module (one state dict, optimizer, checkpoint). The trainer calls :meth:`coarse` and
    :meth:`fine_expectation`; :meth:`inference_model` is the PyTorch reference of the export."""

    kind = "loftr"
    centred = False
    # what ``train --train fine`` trains (the fine FPN maps come from the frozen backbone)
    fine_prefixes = ("loftr.fine_preprocess.", "loftr.loftr_fine.")

    def __init__(self, arch: dict):
        super().__init__()
        self.arch = copy.deepcopy(arch)
        self.loftr = LoFTR(pretrained=None, config=make_config(arch))
        self.loftr.train()
        h = arch.get("head")
        d = arch["block_dims"][2]
        self.head = PatchEmbeddingHead(d, h["d2"], h["d3"], h["embed_dim"], h["out_dim"]) if h else None
        if self.head is not None:
            self.head.lam.requires_grad_(False)  # the joint similarity is not used (module docstring)
        self.temperature = DSMAX_TEMPERATURE
        self.W = int(arch.get("fine_window", 5))

    # ----------------------------------------------------------------------------------------
    def coarse(self, image0: torch.Tensor, image1: torch.Tensor) -> dict:
        """Backbone, position encoding, coarse transformer (+ head) of a batch of same-size pairs
        [B,1,H,W]: ``f0, f1`` [B, L, C] transformer outputs; ``q0, q1`` [B, L, Q] patch
        embeddings (or None); ``sim`` [B, L, L] = f0 . f1 / C / temperature, the logits of the
        dual softmax the Rust LoFTR computes; the 1/2 maps for the fine stage."""
        B = image0.shape[0]
        m = self.loftr
        feats_c, feats_f = m.backbone(torch.cat([image0, image1], 0))
        hc, wc = feats_c.shape[2:]
        c = m.pos_encoding(feats_c).flatten(2).transpose(1, 2)
        f0, f1 = m.loftr_coarse(c[:B], c[B:], None, None)
        C = f0.shape[-1]
        q0 = q1 = None
        if self.head is not None:
            grid = lambda f: f.transpose(1, 2).reshape(B, C, hc, wc)  # noqa: E731
            q0 = self.head(grid(f0)).flatten(2).transpose(1, 2)
            q1 = self.head(grid(f1)).flatten(2).transpose(1, 2)
        with torch.autocast(device_type=f0.device.type, enabled=False):  # logits in f32
            a, b = f0.float() / C ** .5, f1.float() / C ** .5
            sim = torch.einsum("nlc,nsc->nls", a, b) / self.temperature
        hf, wf = feats_f.shape[2:]
        return dict(f0=f0, f1=f1, q0=q0, q1=q1, sim=sim, hw_c=(hc, wc), hw_f=(hf, wf),
                    feat_f0=feats_f[:B], feat_f1=feats_f[B:], B=B)

    def fine_expectation(self, co: dict, b_ids: torch.Tensor, i_ids: torch.Tensor, j_ids: torch.Tensor):
        """Upstream's fine stage at the coarse matches (b, i, j): the windows (``FinePreprocess``),
        the fine transformer, and ``FineMatching``'s expectation: [M, 3] = normalised (x, y) in
        [-1, 1] over the window and the std (the supervision ``expec_f``)."""
        m = self.loftr
        data = {"hw0_f": co["hw_f"], "hw0_c": co["hw_c"], "b_ids": b_ids, "i_ids": i_ids, "j_ids": j_ids}
        w0, w1 = m.fine_preprocess(co["feat_f0"], co["feat_f1"], co["f0"], co["f1"], data)
        w0, w1 = m.loftr_fine(w0, w1)
        M, WW, C = w0.shape
        W = int(math.sqrt(WW))
        with torch.autocast(device_type=w0.device.type, enabled=False):
            w0, w1 = w0.float(), w1.float()
            sim = torch.einsum("mc,mrc->mr", w0[:, WW // 2, :], w1)
            heat = torch.softmax(sim / C ** .5, dim=1)
            grid = create_meshgrid(W, W, normalized_coordinates=True, device=heat.device, dtype=heat.dtype).reshape(WW, 2)
            coords = heat @ grid  # = kornia dsnt.spatial_expectation2d (x, y)
            var = heat @ grid ** 2 - coords ** 2
            std = torch.sqrt(var.clamp(min=1e-10)).sum(-1)
        return torch.cat([coords, std[:, None]], -1)

    # ----------------------------------------------------------------------------------------
    def inference_model(self) -> nn.Module:
        """kornia's LoFTR (eval, f32, no head) in a module that writes upstream's ``data``
        entries (``i_ids``, ``j_ids``, ``mconf``, ``mkpts0_f``, ``mkpts1_f``, ``expec_f``...), as
        ``efficientloftr_inference.LoFTR`` does: what the exported ``.mgw`` runs."""
        return LoftrInference(copy.deepcopy(self.loftr).float().eval())

    def export_state_dict(self) -> Dict[str, torch.Tensor]:
        """kornia's (= zju3dv's) keys, training form: what ``matchgs convert`` reads. The patch
        head is left out (module docstring)."""
        return {k: t.detach().float().contiguous().clone() for k, t in self.loftr.state_dict().items()
                if not k.endswith("num_batches_tracked")}

    def convert_config(self) -> dict:
        """The ``matchgs.config`` metadata ``matchgs convert --strict`` needs (what shapes cannot
        show), in upstream's lower-case LoFTR names."""
        cfg = self.loftr.config
        return {"coarse": {"nhead": cfg["coarse"]["nhead"], "layer_names": list(cfg["coarse"]["layer_names"]),
                           "temp_bug_fix": bool(cfg["coarse"]["temp_bug_fix"])},
                "fine": {"nhead": cfg["fine"]["nhead"], "layer_names": list(cfg["fine"]["layer_names"])},
                "fine_window_size": int(cfg["fine_window_size"]),
                "match_coarse": {"thr": float(cfg["match_coarse"]["thr"]),
                                 "border_rm": int(cfg["match_coarse"]["border_rm"]),
                                 "dsmax_temperature": float(cfg["match_coarse"]["dsmax_temperature"]),
                                 "match_type": cfg["match_coarse"]["match_type"]},
                "matchgs": {"output_offset": LOFTR_OUTPUT_OFFSET}}


class LoftrInference(nn.Module):
    """kornia ``LoFTR.forward`` run on ``data`` = {"image0", "image1"}, with its internal
    dictionary (coarse and fine matches) written back into ``data``. ``coarse_matching`` is
    kornia's module (``.thr``, ``.border_rm`` settable); ``output_offset`` 0."""

    output_offset = LOFTR_OUTPUT_OFFSET

    def __init__(self, loftr: LoFTR):
        super().__init__()
        self.loftr = loftr

    @property
    def coarse_matching(self):
        return self.loftr.coarse_matching

    def forward(self, data: dict) -> dict:
        cap = {}
        hook = self.loftr.fine_matching.register_forward_hook(lambda mod, inp, out: cap.update(inp[2]))
        try:
            self.loftr({"image0": data["image0"], "image1": data["image1"]})
        finally:
            hook.remove()
        data.update(cap)
        return data
