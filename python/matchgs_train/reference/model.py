"""Upstream EfficientLoFTR models (``efficientloftr_inference``) in named architecture variants,
with seeded random weights and BatchNorm statistics calibrated on real photographs.

Nothing in the upstream package is modified. Small variants are built by replacing, for the
duration of the constructor call only, the ``create_RepVGG`` name that
``efficientloftr_inference.loftr.backbone.backbone.RepVGG_8_1_align`` calls, with one that builds
``RepVGG(num_blocks=..., width_multiplier=...)`` from the same package.
"""
from __future__ import annotations

import contextlib
import copy
from typing import Dict, List

import numpy as np
import torch
import torch.nn as nn

import efficientloftr_inference.loftr.backbone.backbone as _upstream_backbone
from efficientloftr_inference import LoFTR, full_config, reparameter
from efficientloftr_inference.loftr.backbone.repvgg import RepVGG

from .images import calibration_batch

# --------------------------------------------------------------------------------------------
# Variants
# --------------------------------------------------------------------------------------------
# num_blocks: RepVGG blocks in layer1, layer2, layer3 (layer0 is always one block, 1 -> block_dims[0]).
# block_dims: widths of the 1/2, 1/4, 1/8 maps. d_model == block_dims[2] (the backbone output feeds
#   the transformer directly and fine_preprocess.layer3_outconv takes block_dims[2] channels).
# The fine feature width is block_dims[0]; upstream slices its last `local_regress_slicedim` = 8
#   channels off for stage 2, so block_dims[0] must be > 8 for stage 1 to have any channel.
VARIANTS: Dict[str, dict] = {
    # Upstream full config exactly (RepVGG-A1-like, 8-layer transformer).
    "released": dict(num_blocks=[2, 4, 14], block_dims=[64, 128, 256], nhead=8,
                     layer_names=["self", "cross"] * 4, npe=[832, 832, 832, 832]),
    # Small: fine dim 16 (8 stage-1 + 8 stage-2 channels), d_model 48 with head dim 12 (neither a
    # multiple of 16: SIMD tails), 4 layers.
    "small_a": dict(num_blocks=[1, 2, 2], block_dims=[16, 32, 48], nhead=4,
                    layer_names=["self", "cross", "self", "cross"], npe=[832, 832, 832, 832]),
    # Another shape: fine dim 24 (16 + 8), layer2 with a single (strided, identity-free) block,
    # layer2 width == layer3 width, head dim 16, 2 layers, and a non-trivial RoPE npe rescale
    # (positions multiplied by 832/640).
    "small_b": dict(num_blocks=[2, 1, 3], block_dims=[24, 32, 32], nhead=2,
                    layer_names=["self", "cross"], npe=[832, 832, 640, 640]),
}

# Key prefix used for this variant's committed training-form state dicts (fixtures): exercises the
# converter's handling of Lightning checkpoints ("matcher.") and of plain state dicts ("").
KEY_PREFIX = {"released": "", "small_a": "", "small_b": "matcher."}

# Default seeds (each fixture records the seed it used).
DEFAULT_SEED = {"released": 0, "small_a": 1, "small_b": 2}


def make_config(variant: str) -> dict:
    """Upstream config dict (``full_config()`` with the variant's architecture keys set)."""
    v = VARIANTS[variant]
    cfg = full_config()
    cfg["backbone"]["block_dims"] = list(v["block_dims"])
    cfg["coarse"]["d_model"] = v["block_dims"][2]
    cfg["coarse"]["d_ffn"] = v["block_dims"][2]  # unused upstream; kept consistent
    cfg["coarse"]["nhead"] = v["nhead"]
    cfg["coarse"]["layer_names"] = list(v["layer_names"])
    cfg["coarse"]["npe"] = list(v["npe"])
    return cfg


def _width_multiplier(block_dims: List[int]) -> List[float]:
    wm = [block_dims[0] / 64.0, block_dims[1] / 128.0, block_dims[2] / 256.0, 1.0]
    # RepVGG computes widths as int(64*wm0), int(128*wm1), int(256*wm2) and the stem as
    # min(64, int(64*wm0)): check that this reproduces block_dims exactly.
    got = [min(64, int(64 * wm[0])), int(64 * wm[0]), int(128 * wm[1]), int(256 * wm[2])]
    want = [block_dims[0], block_dims[0], block_dims[1], block_dims[2]]
    if got != want:
        raise ValueError(f"block_dims {block_dims} not representable by RepVGG width multipliers")
    return wm


@contextlib.contextmanager
def _backbone_builder(num_blocks: List[int], block_dims: List[int]):
    wm = _width_multiplier(block_dims)
    for n in num_blocks:
        if n < 1:
            raise ValueError("each stage needs at least one block")
    original = _upstream_backbone.create_RepVGG

    def create_small_repvgg(deploy=False, use_checkpoint=False):
        return RepVGG(num_blocks=list(num_blocks) + [1], num_classes=1000, width_multiplier=wm,
                      override_groups_map=None, deploy=deploy, use_checkpoint=use_checkpoint)

    _upstream_backbone.create_RepVGG = create_small_repvgg
    try:
        yield
    finally:
        _upstream_backbone.create_RepVGG = original


def _bn_modules(module: nn.Module):
    return [m for m in module.modules() if isinstance(m, nn.BatchNorm2d)]


def _randomise_affine(model: nn.Module, gen: torch.Generator) -> None:
    """Non-trivial BN / LayerNorm affine parameters so that fusion and norms are really tested."""
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, nn.BatchNorm2d):
                n = m.num_features
                m.weight.copy_(1.0 + 0.25 * (2.0 * torch.rand(n, generator=gen) - 1.0))
                m.bias.copy_(0.1 * torch.randn(n, generator=gen))
            elif isinstance(m, nn.LayerNorm):
                n = m.normalized_shape[0]
                m.weight.copy_(1.0 + 0.1 * torch.randn(n, generator=gen))
                m.bias.copy_(0.05 * torch.randn(n, generator=gen))


def _run_bn_calibration(bns, fn) -> None:
    """Run ``fn`` once with ``bns`` in train mode, cumulative averaging (momentum=None) from reset
    statistics. With a single batch this sets running_mean/var to that batch's mean and unbiased
    variance, so downstream layers saw (up to n/(n-1)) the same normalisation they get in eval."""
    for bn in bns:
        bn.reset_running_stats()
        bn.momentum = None
        bn.train()
    with torch.no_grad():
        fn()
    for bn in bns:
        bn.eval()
        bn.momentum = 0.1  # upstream default, so a later train() behaves as usual


# Conditioning of the random weights so that coarse matching behaves like a matcher's (see
# condition_for_matching). Recorded in every fixture's meta.json.
CONDITIONING = {"residual_eps": 0.05, "final_norm_gain": 4.0, "message_gain": 0.5}


def calibrate_backbone_bn(model: LoFTR, images: torch.Tensor) -> None:
    """Backbone BNs: one train-mode pass over ``images`` [N,1,H,W] in [0,1]."""
    model.eval()
    _run_bn_calibration(_bn_modules(model.backbone), lambda: model.backbone(images))
    model.eval()


def calibrate_fine_bn(model: LoFTR, images: torch.Tensor) -> None:
    """The two fine_preprocess BNs, on features from the (calibrated) backbone and transformer,
    computed as LoFTR.forward does (transformer output / sqrt(d_model)); image k is paired with
    image k+1 of the batch for cross attention."""
    model.eval()
    with torch.no_grad():
        out = model.backbone(images)
        feat_c = out["feats_c"]
        f0, _ = model.loftr_coarse(feat_c, torch.roll(feat_c, 1, dims=0))
        f0 = f0 / f0.shape[1] ** 0.5
    fp = model.fine_preprocess
    _run_bn_calibration(_bn_modules(fp), lambda: fp.inter_fpn(f0, out["feats_x2"], out["feats_x1"], 8))
    model.eval()


def condition_for_matching(model: LoFTR, residual_eps: float, final_norm_gain: float,
                           message_gain: float) -> None:
    """Reshape the random weights (not the code) so that the coarse features of a random model
    give tens of mutual matches at the upstream threshold 0.2.

    With plain random weights the transformer output is dominated by the non-negative backbone
    features (a large common component and very unequal norms): the dual softmax then saturates
    on a few "hub" cells and almost nothing passes 0.2. Here:

    * the residual stream is shrunk by ``residual_eps``: the last backbone block's BN affine
      (all three branches) and the ``norm2`` affine of every transformer layer but the last are
      multiplied by it, and every layer's ``mlp.0`` columns that read the residual stream
      (``weight[:, :d_model]``) are divided by it. Since LayerNorm (norm1), max-pool, the
      depthwise aggregation and ReLU are (nearly) scale-equivariant, every layer computes what it
      did before; only the final sum changes;
    * the last layer's ``norm2`` weight is multiplied by ``final_norm_gain`` and its bias zeroed,
      so the output is ~ a per-token LayerNorm-normalised vector (like a cosine similarity with
      temperature 0.1 / gain^2);
    * ``mlp.0`` columns that read the attention message (``weight[:, d_model:]``) are multiplied by
      ``message_gain``, which makes features more local while attention still matters.
    """
    with torch.no_grad():
        for mod in model.backbone.layer3[-1].modules():
            if isinstance(mod, nn.BatchNorm2d):
                mod.weight.mul_(residual_eps)
                mod.bias.mul_(residual_eps)
        layers = model.loftr_coarse.layers
        C = layers[0].norm2.weight.shape[0]
        for k, layer in enumerate(layers):
            layer.mlp[0].weight[:, :C].mul_(1.0 / residual_eps)
            layer.mlp[0].weight[:, C:].mul_(message_gain)
            if k < len(layers) - 1:
                layer.norm2.weight.mul_(residual_eps)
                layer.norm2.bias.mul_(residual_eps)
            else:
                layer.norm2.weight.mul_(final_norm_gain)
                layer.norm2.bias.zero_()


def calibrate_batchnorm(model: LoFTR, images: torch.Tensor) -> None:
    """All BatchNorms of a training-form model (backbone, then fine_preprocess)."""
    calibrate_backbone_bn(model, images)
    calibrate_fine_bn(model, images)


def build_model(variant: str, seed: int | None = None, calibrate: bool = True,
                conditioning: dict | None = CONDITIONING) -> LoFTR:
    """An upstream LoFTR (training form, eval mode, CPU, fp32) of the named variant.

    Weights: ``torch.manual_seed(seed)`` then the upstream constructors' own initialisation
    (kaiming for convs, xavier for the transformer), then BN/LN affine parameters drawn from a
    generator seeded with ``seed + 1000``; then backbone BN statistics calibrated on real
    grayscale photographs (``calibration_batch``), ``condition_for_matching(**conditioning)``
    (skipped when ``conditioning`` is None), and the fine_preprocess BN statistics.
    """
    if variant not in VARIANTS:
        raise KeyError(f"unknown variant {variant!r}; known: {sorted(VARIANTS)}")
    if seed is None:
        seed = DEFAULT_SEED[variant]
    v = VARIANTS[variant]
    cfg = make_config(variant)
    torch.manual_seed(seed)
    if variant == "released":
        # The upstream hard-coded backbone, untouched.
        assert v["num_blocks"] == [2, 4, 14] and v["block_dims"] == [64, 128, 256]
        model = LoFTR(config=cfg)
    else:
        with _backbone_builder(v["num_blocks"], v["block_dims"]):
            model = LoFTR(config=cfg)
    gen = torch.Generator().manual_seed(seed + 1000)
    _randomise_affine(model, gen)
    model = model.cpu().eval()  # already fp32; .float() would also cast the fp16 RoPE buffers
    images = calibration_batch((192, 256) if variant == "released" else (128, 160))
    if calibrate:
        calibrate_backbone_bn(model, images)
    if conditioning is not None:
        condition_for_matching(model, **conditioning)
    if calibrate:
        calibrate_fine_bn(model, images)
    return model


def architecture(variant: str) -> dict:
    """JSON-able architecture description of a variant (what meta.json records)."""
    v = VARIANTS[variant]
    cfg = make_config(variant)
    return {
        "num_blocks": [1] + list(v["num_blocks"]),  # layer0..layer3
        "block_dims": list(v["block_dims"]),
        "d_model": cfg["coarse"]["d_model"],
        "nhead": cfg["coarse"]["nhead"],
        "head_dim": cfg["coarse"]["d_model"] // cfg["coarse"]["nhead"],
        "mlp_hidden": 2 * cfg["coarse"]["d_model"],
        "layer_names": list(cfg["coarse"]["layer_names"]),
        "agg_size0": cfg["coarse"]["agg_size0"],
        "agg_size1": cfg["coarse"]["agg_size1"],
        "rope": cfg["coarse"]["rope"],
        "npe": list(cfg["coarse"]["npe"]),
        "fine_window_size": cfg["fine_window_size"],
        "fine_dim": v["block_dims"][0],
        "local_regress_slicedim": cfg["match_fine"]["local_regress_slicedim"],
        "local_regress_temperature": cfg["match_fine"]["local_regress_temperature"],
    }


def state_dict_training_form(model: nn.Module, prefix: str = "") -> Dict[str, torch.Tensor]:
    """Training-form state dict: every key except ``*.num_batches_tracked``, contiguous f32
    (non-float tensors kept as they are), optional key prefix (e.g. ``"matcher."``)."""
    out = {}
    for k, t in model.state_dict().items():
        if k.endswith("num_batches_tracked"):
            continue
        t = t.detach().cpu()
        if t.is_floating_point():
            t = t.float()
        out[prefix + k] = t.contiguous().clone()
    return out


def deploy_form(model: LoFTR) -> LoFTR:
    """deepcopy + upstream ``reparameter()``: RepVGG branches fused into ``rbr_reparam``."""
    m = copy.deepcopy(model)
    reparameter(m)
    return m.eval()


def versions() -> dict:
    import importlib.metadata as md
    return {
        "torch": torch.__version__,
        "numpy": np.__version__,
        "efficientloftr_inference": md.version("efficientloftr-inference"),
        "kornia": md.version("kornia"),
        "scikit-image": md.version("scikit-image"),
    }
