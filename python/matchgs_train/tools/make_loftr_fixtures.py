"""LoFTR parity fixtures from kornia's LoFTR (kornia 0.7.4, `LoFTR(pretrained=None)`, CPU, fp32,
1 thread): seeded random weights (PyTorch's and kornia's initialisers under `torch.manual_seed`),
BatchNorm affine randomised and statistics calibrated on the bundled photographs
(`reference.calibration_batch`, one train-mode pass), then the matcher run on a photo pair.

    ~/.venvs/ref/bin/python -m matchgs_train.tools.make_loftr_fixtures              # committed cases
    ~/.venvs/ref/bin/python -m matchgs_train.tools.make_loftr_fixtures --full --out /tmp/loftr_full

Each case directory holds `weights.safetensors` (upstream layout, BatchNorms unfolded, keys with
the case's prefix), `image0.png`, `image1.png`, `meta.json`, `feat_c0.npy`/`feat_c1.npy`
(coarse transformer outputs [L, C], before /sqrt(C)) and per mode (`full`: thr 0.2, `full_low`: thr 1e-4, above
the underflow of the smallest confidences) `i_ids`, `j_ids` (int64), `mconf`, `mkpts0_f`,
`mkpts1_f`, `std` (float32; the points in kornia's raw frame, which for LoFTR is the pixel frame).
"""
from __future__ import annotations

import argparse
import copy
import json
import os
import shutil

import numpy as np
import torch
from kornia.feature.loftr import LoFTR
from kornia.feature.loftr.loftr import default_cfg
from safetensors.torch import save_file

from .. import REPO_ROOT


def _load_images_module():
    # reference/__init__ imports the EfficientLoFTR package; only its images module is needed here.
    import importlib.util
    path = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "reference", "images.py")
    spec = importlib.util.spec_from_file_location("matchgs_reference_images", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


_images = _load_images_module()
calibration_batch, homography_pair, motorcycle_pair = (
    _images.calibration_batch, _images.homography_pair, _images.motorcycle_pair)


def _bn_modules(module):
    return [m for m in module.modules() if isinstance(m, torch.nn.BatchNorm2d)]


def _randomise_affine(model, gen):
    """Non-trivial BatchNorm and LayerNorm affine parameters (as reference.model does)."""
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                n = m.num_features
                m.weight.copy_(1.0 + 0.25 * (2.0 * torch.rand(n, generator=gen) - 1.0))
                m.bias.copy_(0.1 * torch.randn(n, generator=gen))
            elif isinstance(m, torch.nn.LayerNorm):
                n = m.normalized_shape[0]
                m.weight.copy_(1.0 + 0.1 * torch.randn(n, generator=gen))
                m.bias.copy_(0.05 * torch.randn(n, generator=gen))


def _run_bn_calibration(bns, fn):
    """One train-mode pass with cumulative averaging from reset statistics (reference.model)."""
    for bn in bns:
        bn.reset_running_stats()
        bn.momentum = None
        bn.train()
    with torch.no_grad():
        fn()
    for bn in bns:
        bn.eval()
        bn.momentum = 0.1

VARIANTS = {
    "small_a": dict(initial_dim=16, block_dims=[16, 24, 32], d=32, nhead=4, layers=["self", "cross"],
                    fd=16, fnhead=2, flayers=["self", "cross"]),
    "small_b": dict(initial_dim=24, block_dims=[24, 32, 48], d=48, nhead=4,
                    layers=["self", "cross", "self", "cross"], fd=24, fnhead=4, flayers=["self", "cross"]),
    "released": dict(initial_dim=128, block_dims=[128, 196, 256], d=256, nhead=8, layers=["self", "cross"] * 4,
                     fd=128, fnhead=8, flayers=["self", "cross"]),
}

# (name, variant, seed, pair, size (h, w), temp_bug_fix, key prefix)
CASES = [
    ("loftr_small_a_astronaut_640x480", "small_a", 5, "astronaut", (480, 640), False, ""),
    ("loftr_small_b_motorcycle_352x256_pefix", "small_b", 2, "motorcycle", (256, 352), True, "matcher."),
]
FULL_CASES = [
    ("loftr_released_astronaut_640x480", "released", 3, "astronaut", (480, 640), False, ""),
    ("loftr_released_motorcycle_512x384_pefix", "released", 4, "motorcycle", (384, 512), True, ""),
]


def config_of(v: dict, temp_bug_fix: bool) -> dict:
    cfg = copy.deepcopy(default_cfg)
    cfg["resnetfpn"] = {"initial_dim": v["initial_dim"], "block_dims": list(v["block_dims"])}
    cfg["coarse"].update(d_model=v["d"], d_ffn=v["d"], nhead=v["nhead"], layer_names=list(v["layers"]),
                         temp_bug_fix=temp_bug_fix)
    cfg["fine"].update(d_model=v["fd"], d_ffn=v["fd"], nhead=v["fnhead"], layer_names=list(v["flayers"]))
    return cfg


def build(variant: str, seed: int, temp_bug_fix: bool) -> LoFTR:
    torch.manual_seed(seed)
    model = LoFTR(pretrained=None, config=config_of(VARIANTS[variant], temp_bug_fix))
    gen = torch.Generator().manual_seed(seed + 1000)
    _randomise_affine(model, gen)
    images = calibration_batch((192, 256))
    model.eval()
    _run_bn_calibration(_bn_modules(model.backbone), lambda: model.backbone(images))
    model.eval()
    return model


def pair(kind: str, size):
    if kind == "motorcycle":
        return motorcycle_pair(size)[:2]
    return homography_pair(kind, size)[:2]


def run(model, img0, img1, thr):
    cap = {}
    model.coarse_matching.thr = thr
    h1 = model.loftr_coarse.register_forward_hook(lambda m, i, o: cap.update(feat=[t[0].clone() for t in o]))
    h2 = model.fine_matching.register_forward_hook(lambda m, i, o: cap.update(data=i[2]))
    t = lambda im: torch.from_numpy(im.astype(np.float32) / 255.0)[None, None]
    with torch.no_grad():
        out = model({"image0": t(img0), "image1": t(img1)})
    h1.remove()
    h2.remove()
    d = cap["data"]
    return cap["feat"], {
        "i_ids": d["i_ids"].numpy().astype(np.int64),
        "j_ids": d["j_ids"].numpy().astype(np.int64),
        "mconf": d["mconf"].numpy().astype(np.float32),
        "mkpts0_f": out["keypoints0"].numpy().astype(np.float32),
        "mkpts1_f": out["keypoints1"].numpy().astype(np.float32),
        "std": d["expec_f"][:, 2].numpy().astype(np.float32),
    }


def make(case, out_root):
    name, variant, seed, kind, size, fix, prefix = case
    d = os.path.join(out_root, name)
    shutil.rmtree(d, ignore_errors=True)
    os.makedirs(d)
    model = build(variant, seed, fix)
    img0, img1 = pair(kind, size)
    from PIL import Image
    Image.fromarray(img0).save(os.path.join(d, "image0.png"))
    Image.fromarray(img1).save(os.path.join(d, "image1.png"))
    sd = {prefix + k: v.contiguous() for k, v in model.state_dict().items() if not k.endswith("num_batches_tracked")}
    save_file(sd, os.path.join(d, "weights.safetensors"))
    counts = {}
    for mode, thr in [("full", 0.2), ("full_low", 1e-4)]:
        feat, res = run(model, img0, img1, thr)
        os.makedirs(os.path.join(d, mode))
        for k, v in res.items():
            np.save(os.path.join(d, mode, f"{k}.npy"), v)
        counts[mode] = int(len(res["i_ids"]))
    np.save(os.path.join(d, "feat_c0.npy"), feat[0].numpy().astype(np.float32))
    np.save(os.path.join(d, "feat_c1.npy"), feat[1].numpy().astype(np.float32))
    v = VARIANTS[variant]
    meta = {
        "variant": variant, "architecture": v, "seed": seed, "pair": kind, "size_hw": list(size),
        "temp_bug_fix": fix, "key_prefix": prefix, "fine_window": 5, "thr": {"full": 0.2, "full_low": 1e-4},
        "border_rm": 2, "dsmax_temperature": 0.1, "num_matches": counts,
        "versions": {"torch": torch.__version__, "kornia": __import__("kornia").__version__,
                     "numpy": np.__version__},
        "random_init": "torch.manual_seed(seed) around LoFTR(pretrained=None, config); BN/LayerNorm affine "
                       "randomised (generator seed+1000); backbone BN statistics from one train-mode pass "
                       "over reference.calibration_batch((192, 256)) with momentum None",
    }
    with open(os.path.join(d, "meta.json"), "w") as f:
        json.dump(meta, f, indent=1)
    print(name, counts)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=os.path.join(REPO_ROOT, "fixtures", "loftr"))
    ap.add_argument("--full", action="store_true", help="the released-size cases (not committed)")
    a = ap.parse_args()
    torch.set_num_threads(1)
    for case in FULL_CASES if a.full else CASES:
        make(case, a.out)


if __name__ == "__main__":
    main()
