"""Parity fixtures for the Rust inference, from the upstream PyTorch EfficientLoFTR (CPU, fp32).

    python -m matchgs_train.tools.make_parity_fixtures   # all committed cases -> fixtures/parity/
    python -m matchgs_train.tools.make_parity_fixtures --case small_a_camera_homography
    python -m matchgs_train.tools.make_parity_fixtures --variant released --pair motorcycle --size 640x480 --out /tmp/parity_full

Sizes are WIDTHxHEIGHT. Each case is written to OUT/<case>/ (layout: fixtures/README.md). The
reference outputs come from the deploy form (upstream ``reparameter()``) of the model whose
training-form state dict is ``weights.safetensors``.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
import warnings

import numpy as np
import torch

from .. import REPO_ROOT
from ..patch_head import PatchEmbeddingHead, attach_head
from ..reference import (CONDITIONING, DEFAULT_SEED, KEY_PREFIX, architecture, build_model, deploy_form,
                         homography_pair, make_config, motorcycle_pair, state_dict_training_form, to_tensor,
                         versions)

warnings.filterwarnings("ignore", message=".*CUDA is not available.*")
warnings.filterwarnings("ignore", message=".*autocast.*")

# Opt-mode logit threshold: upstream's opt config uses 25 on trained weights. The conditioned
# random models (matchgs_train.reference.model.condition_for_matching) have logits ~ 160 * cosine and their
# raw-logit mutual nearest neighbours lie densely in ~[100, 170]; unless a case fixes `opt_thr`,
# the threshold is placed in the widest gap of the middle half of those logits (pick_opt_threshold)
# so that it cuts some, keeps some, and is far from every decision. meta.json records it.

# Committed cases. size = (H, W); size1 = image-1 size when it differs.
# debug: which layer-by-layer dumps to store (image 0 only); conf_matrix: in which modes to store
# the [L0, L1] matrix. Both only where small, to keep fixtures/ under 8 MB.
COARSE_DEBUG = ("feats_c_0", "coarse_layers_0")
CASES = {
    # seed 5: the first seed from 1 with safe margins (the search below, made explicit so that the
    # head case can share these base weights).
    "small_a_camera_homography": dict(variant="small_a", pair="homography", source="camera",
                                      size=(128, 192), seed=5, debug=COARSE_DEBUG),
    "small_a_motorcycle": dict(variant="small_a", pair="motorcycle", size=(160, 224)),
    "small_b_astronaut_homography": dict(variant="small_b", pair="homography", source="astronaut",
                                         size=(128, 160), conf_matrix=("opt",),
                                         debug=COARSE_DEBUG + ("feats_x2_0",)),
    "small_b_motorcycle": dict(variant="small_b", pair="motorcycle", size=(128, 192)),
    "small_b_chelsea_homography_mixed_sizes": dict(variant="small_b", pair="homography",
                                                   source="chelsea", size=(128, 160),
                                                   size1=(160, 192)),
    # Same base weights (seed) and images as small_a_camera_homography, plus the head.
    "small_a_head_camera_homography": dict(variant="small_a", pair="homography", source="camera",
                                           size=(128, 192), seed=5,
                                           head=dict(d2=32, d3=16, embed_dim=40, out_dim=24,
                                                     lam=2.5, seed=8)),
}


def parse_size(s: str):
    w, h = s.lower().split("x")
    return int(h), int(w)


def save_npy(case_dir, rel, arr, files):
    """np.save (little-endian, C order) to case_dir/rel and record shape/dtype in ``files``."""
    arr = np.ascontiguousarray(arr)
    if arr.dtype.byteorder == ">":
        arr = arr.astype(arr.dtype.newbyteorder("<"))
    np.save(os.path.join(case_dir, rel), arr)
    files[rel] = {"shape": list(arr.shape), "dtype": str(arr.dtype)}


def save_png(path, img_u8):
    from PIL import Image
    Image.fromarray(img_u8, mode="L").save(path, optimize=True)
    back = np.asarray(Image.open(path))
    assert back.dtype == np.uint8 and np.array_equal(back, img_u8), "PNG round trip failed"


MODES = ("full", "opt", "full_thr0")


def mode_settings(variant: str, cfg: dict, opt_thr=None) -> dict:
    mc = cfg["match_coarse"]
    base = dict(border_rm=mc["border_rm"], dsmax_temperature=mc["dsmax_temperature"])
    return {
        "full": dict(base, thr=mc["thr"], skip_softmax=False, fp16matmul=False),
        "opt": dict(base, thr=opt_thr, skip_softmax=True, fp16matmul=True),
        "full_thr0": dict(base, thr=0.0, skip_softmax=False, fp16matmul=False),
    }


class Recorder:
    """Hooks that capture intermediates of one upstream forward without touching upstream code."""

    def __init__(self, model):
        self.backbone_calls, self.layer_calls, self.coarse_c = [], {}, None
        self.handles = [model.backbone.register_forward_hook(self._bb)]
        for k, layer in enumerate(model.loftr_coarse.layers):
            self.layer_calls[k] = []
            self.handles.append(layer.register_forward_hook(self._layer(k)))
        self.handles.append(model.fine_matching.register_forward_pre_hook(self._pre_fine))
        self.handles.append(model.loftr_coarse.register_forward_hook(self._tr))

    def _bb(self, mod, args, out):
        self.backbone_calls.append({k: v.detach().clone() for k, v in out.items() if v is not None})

    def _layer(self, k):
        def hook(mod, args, out):
            self.layer_calls[k].append(out.detach().clone())
        return hook

    def _tr(self, mod, args, out):
        self.tr_out = (out[0].detach().clone(), out[1].detach().clone())

    def _pre_fine(self, mod, args):
        data = args[2]
        self.coarse_c = (data["mkpts0_c"].clone(), data["mkpts1_c"].clone())

    def remove(self):
        for h in self.handles:
            h.remove()


def run_mode(model, img0_u8, img1_u8, settings):
    cm = model.coarse_matching
    cm.thr = settings["thr"]
    cm.skip_softmax = settings["skip_softmax"]
    cm.fp16matmul = settings["fp16matmul"]
    cm.border_rm = settings["border_rm"]
    cm.temperature = settings["dsmax_temperature"]
    rec = Recorder(model)
    data = {"image0": to_tensor(img0_u8), "image1": to_tensor(img1_u8)}
    try:
        with torch.no_grad():
            model(data)
    finally:
        rec.remove()
    return data, rec


def mnn_rel_gap(conf, i_ids, j_ids):
    """Smallest relative gap, over the matches, between a match's confidence and the runner-up
    in its row or column (tiny gaps are where an independent implementation may pick another
    nearest neighbour)."""
    c = conf[0].double()
    if i_ids.numel() == 0:
        return None
    rows = c[i_ids]                      # [M, L1]
    cols = c[:, j_ids].T                 # [M, L0]
    best = c[i_ids, j_ids]
    r2 = rows.clone(); r2[torch.arange(len(i_ids)), j_ids] = -float("inf")
    c2 = cols.clone(); c2[torch.arange(len(i_ids)), i_ids] = -float("inf")
    second = torch.maximum(r2.max(1)[0], c2.max(1)[0])
    gap = (best - second) / best.abs().clamp_min(1e-300)
    return float(gap.min())


def border_mnn_candidates(conf, hw0c, hw1c, b):
    """Pairs that pass border removal and the mutual-nearest test, before the threshold."""
    c = conf[0]
    mnn = (c == c.max(dim=1, keepdim=True)[0]) & (c == c.max(dim=0, keepdim=True)[0])
    m = mnn.view(hw0c[0], hw0c[1], hw1c[0], hw1c[1]).clone()
    if b > 0:
        m[:b] = False; m[-b:] = False; m[:, :b] = False; m[:, -b:] = False
        m[:, :, :b] = False; m[:, :, -b:] = False; m[:, :, :, :b] = False; m[:, :, :, -b:] = False
    return c[m.view(c.shape)]


def cfg_of(variant):
    return make_config(variant)


# A mode's threshold decision is "safe" when no border-free mutual-nearest candidate lies within
# this relative distance of the threshold. An independent f32 implementation differs from the
# reference by ~1e-3 logit units here (logits ~ 160 * cosine); a dual-softmax confidence moves by
# about that much relatively, a raw logit by ~1e-5 relatively.
THR_MARGIN_REL = {"full": 1e-2, "opt": 2.5e-3}
TINY_CONF = 1e-30  # thr-0 mode: a kept confidence this small could underflow elsewhere


def margin_problems(modes):
    out = []
    for mode, (_, _, mm) in modes.items():
        thr = mm["thr"]
        lo, hi = mm["min_conf_kept"], mm["max_conf_rejected"]
        if thr == 0.0:
            if lo is not None and lo < TINY_CONF:
                out.append(f"{mode}: kept conf {lo:.3g} could underflow")
            continue
        tol = THR_MARGIN_REL["opt" if mm["skip_softmax"] else "full"] * abs(thr)
        if lo is not None and lo - thr < tol:
            out.append(f"{mode}: kept {lo:.6g} within {tol:.3g} of thr {thr:g}")
        if hi is not None and thr - hi < tol:
            out.append(f"{mode}: rejected {hi:.6g} within {tol:.3g} of thr {thr:g}")
    return out


def pick_opt_threshold(cand: torch.Tensor) -> float:
    v = np.sort(cand.double().numpy())
    n = len(v)
    if n < 2:
        return 25.0
    lo, hi = n // 4, max(n // 4 + 1, (3 * n) // 4)
    gaps = v[lo + 1:hi + 1] - v[lo:hi]
    k = lo + int(np.argmax(gaps))
    return float(round((v[k] + v[k + 1]) / 2.0, 2))


def compute_case(name, spec, seed, img0, img1, settings):
    """Build the model for ``seed``, run every mode on the deploy form; nothing is written."""
    variant = spec["variant"]
    model = build_model(variant, seed)
    cfg = cfg_of(variant)
    head_meta = None
    if spec.get("head"):
        hs = spec["head"]
        torch.manual_seed(hs["seed"])
        head = PatchEmbeddingHead(cfg["coarse"]["d_model"], hs["d2"], hs["d3"], hs["embed_dim"],
                                  hs["out_dim"], lam=hs["lam"]).float().eval()
        attach_head(model, head)
        head_meta = dict(d_model=cfg["coarse"]["d_model"], d2=hs["d2"], d3=hs["d3"],
                         embed_dim=hs["embed_dim"], out_dim=hs["out_dim"], **{"lambda": hs["lam"]},
                         init_seed=hs["seed"], init="torch.manual_seed(init_seed), PyTorch default "
                         "nn.Linear / nn.Conv2d initialisation", leaky_relu_slope=0.01,
                         l2_eps=1e-12, key_prefix="patch_head.")
    prefix = KEY_PREFIX[variant]
    sd = state_dict_training_form(model, prefix="")
    sd = {(k if k.startswith("patch_head.") else prefix + k): v for k, v in sd.items()}
    deploy = deploy_form(model)
    modes = {}
    for mode in MODES:
        st = dict(settings[mode])
        probe = st["thr"] is None  # opt mode: first find the candidates, then place the threshold
        data, rec = run_mode(deploy, img0, img1, dict(st, thr=float("inf")) if probe else st)
        if probe:
            cand = border_mnn_candidates(data["conf_matrix"], tuple(data["hw0_c"]),
                                         tuple(data["hw1_c"]), st["border_rm"])
            st["thr"] = pick_opt_threshold(cand)
            st["thr_choice"] = ("centre of the widest gap between consecutive border-free "
                                "mutual-nearest logits in their middle half, rounded to 0.01")
            data, rec = run_mode(deploy, img0, img1, st)
        M = int(data["i_ids"].shape[0])
        assert M == 0 or int(data["b_ids"].max()) == 0
        conf = data["conf_matrix"]
        cand = border_mnn_candidates(conf, tuple(data["hw0_c"]), tuple(data["hw1_c"]), st["border_rm"])
        above, below = cand[cand > st["thr"]], cand[cand <= st["thr"]]
        mm = dict(st)
        mm.update(num_matches=M, num_mnn_candidates=int(cand.numel()),
                  min_conf_kept=float(above.min()) if above.numel() else None,
                  max_conf_rejected=float(below.max()) if below.numel() else None,
                  min_mnn_rel_gap=mnn_rel_gap(conf, data["i_ids"], data["j_ids"]))
        if mode == "full_thr0":
            mm["note"] = ("thr 0 with the strict '>' keeps every border-free mutual nearest "
                          "neighbour whose confidence did not underflow to exactly 0")
        modes[mode] = (data, rec, mm)
    return dict(model=model, deploy=deploy, sd=sd, head_meta=head_meta, prefix=prefix, modes=modes)


def make_case(name, spec, out_root, threads, seed=None, search_seeds=20):
    t0 = time.time()
    variant = spec["variant"]
    seed_fixed = seed is not None or "seed" in spec
    seed = seed if seed is not None else spec.get("seed", DEFAULT_SEED[variant])
    size0 = spec["size"]
    size1 = spec.get("size1") or size0
    if spec["pair"] == "homography":
        img0, img1, pair_info = homography_pair(spec["source"], size0, size1)
    elif spec["pair"] == "motorcycle":
        if size1 != size0:
            raise ValueError("the motorcycle pair has one size")
        img0, img1, pair_info = motorcycle_pair(size0)
    else:
        raise ValueError(f"unknown pair {spec['pair']!r}")
    for (h, w) in (size0, size1):
        if h % 32 or w % 32:
            raise ValueError(f"sizes must be multiples of 32, got {w}x{h}")

    settings = mode_settings(variant, cfg_of(variant), spec.get("opt_thr"))
    conf_modes = spec.get("conf_matrix", ())
    debug = spec.get("debug", ())
    seeds = [seed] if (seed_fixed or search_seeds <= 1) else [seed + k for k in range(search_seeds)]
    for attempt_seed in seeds:
        run = compute_case(name, spec, attempt_seed, img0, img1, settings)
        problems = margin_problems(run["modes"])
        if not problems:
            break
        if len(seeds) > 1:
            print(f"  {name}: seed {attempt_seed} rejected ({'; '.join(problems)})")
    else:
        if len(seeds) > 1:
            raise RuntimeError(f"{name}: no seed in {seeds} gives safe threshold margins")
        print(f"  WARNING {name}: threshold decisions close to the threshold (compare match sets "
              f"with a tolerance): {'; '.join(problems)}")
    seed = attempt_seed
    deploy, sd, head_meta, prefix = run["deploy"], run["sd"], run["head_meta"], run["prefix"]
    cfg = cfg_of(variant)

    case_dir = os.path.join(out_root, name)
    if os.path.isdir(case_dir):
        shutil.rmtree(case_dir)
    os.makedirs(case_dir)
    files = {}
    from safetensors.torch import save_file
    save_file(sd, os.path.join(case_dir, "weights.safetensors"),
              metadata={"format": "pt"})  # one entry: deterministic bytes (see make_fusion_fixtures)
    os.chmod(os.path.join(case_dir, "weights.safetensors"), 0o644)
    save_png(os.path.join(case_dir, "image0.png"), img0)
    save_png(os.path.join(case_dir, "image1.png"), img1)

    mode_meta = {}
    for mode in MODES:
        data, rec, mm = run["modes"][mode]
        os.makedirs(os.path.join(case_dir, mode))
        M = mm["num_matches"]
        mkc0, mkc1 = rec.coarse_c
        save_npy(case_dir, f"{mode}/mkpts0_c.npy", mkc0.float().numpy(), files)
        save_npy(case_dir, f"{mode}/mkpts1_c.npy", mkc1.float().numpy(), files)
        save_npy(case_dir, f"{mode}/mkpts0_f.npy", data["mkpts0_f"].float().numpy(), files)
        save_npy(case_dir, f"{mode}/mkpts1_f.npy", data["mkpts1_f"].float().numpy(), files)
        save_npy(case_dir, f"{mode}/mconf.npy", data["mconf"].float().numpy(), files)
        save_npy(case_dir, f"{mode}/i_ids.npy", data["i_ids"].to(torch.int64).numpy(), files)
        save_npy(case_dir, f"{mode}/j_ids.npy", data["j_ids"].to(torch.int64).numpy(), files)
        if M:
            save_npy(case_dir, f"{mode}/idx_l.npy", data["idx_l"].reshape(-1).to(torch.int64).numpy(), files)
            save_npy(case_dir, f"{mode}/idx_r.npy", data["idx_r"].reshape(-1).to(torch.int64).numpy(), files)
        mm["conf_matrix_stored"] = mode in conf_modes
        if mm["conf_matrix_stored"]:
            save_npy(case_dir, f"{mode}/conf_matrix.npy", data["conf_matrix"][0].float().numpy(), files)
        mode_meta[mode] = mm
        print(f"  {name} seed={seed} {mode:9s} thr={mm['thr']:<6g} matches={M:4d} "
              f"mnn_candidates={mm['num_mnn_candidates']} min_kept={mm['min_conf_kept']} "
              f"max_rejected={mm['max_conf_rejected']} min_mnn_rel_gap={mm['min_mnn_rel_gap']}")
    first = run["modes"][MODES[0]][:2]
    data, rec = first
    f0, f1 = rec.tr_out  # [1, C, H, W] transformer outputs (before any /sqrt(C))
    C = f0.shape[1]
    feat_c0 = f0[0].permute(1, 2, 0).reshape(-1, C).numpy()
    feat_c1 = f1[0].permute(1, 2, 0).reshape(-1, C).numpy()
    save_npy(case_dir, "feat_c0.npy", feat_c0, files)
    save_npy(case_dir, "feat_c1.npy", feat_c1, files)
    if head_meta is not None:
        save_npy(case_dir, "q0.npy", data["q0"][0].float().numpy(), files)
        save_npy(case_dir, "q1.npy", data["q1"][0].float().numpy(), files)

    # RoPE tables actually used (first self layer), sliced to image 0's aggregated grid; float16.
    rope_layer = next((l for l in deploy.loftr_coarse.layers if l.rope), None)
    agg = cfg["coarse"]["agg_size0"]
    if rope_layer is not None:
        hq, wq = f0.shape[2] // agg, f0.shape[3] // agg
        save_npy(case_dir, "rope_cos_0.npy", rope_layer.rope_pos_enc.cos[0, :hq, :wq].numpy(), files)
        save_npy(case_dir, "rope_sin_0.npy", rope_layer.rope_pos_enc.sin[0, :hq, :wq].numpy(), files)

    # Layer-by-layer dumps for image 0.
    bb0 = rec.backbone_calls[0]
    debug_arrays = {
        "feats_x1_0.npy": bb0["feats_x1"][0].numpy(),
        "feats_x2_0.npy": bb0["feats_x2"][0].numpy(),
        "feats_c_0.npy": bb0["feats_c"][0].numpy(),
    }
    for k, calls in rec.layer_calls.items():
        debug_arrays[f"coarse_layer{k}_0.npy"] = calls[0][0].permute(1, 2, 0).reshape(-1, C).numpy()
    n_layers = len(rec.layer_calls)
    dumped = []
    for want in debug:
        if want == "coarse_layers_0":
            # the last layer's output is feat_c0 itself: not repeated
            dumped += [f"coarse_layer{k}_0.npy" for k in range(n_layers - 1)]
        else:
            dumped.append(want + ".npy")
    for k in dumped:
        save_npy(case_dir, k, debug_arrays[k], files)

    meta = {
        "case": name,
        "variant": variant,
        "seed": seed,
        "seed_choice": ("fixed by the case definition" if seed_fixed else
                        f"first seed from {seeds[0]} whose threshold decisions have safe margins"),
        "architecture": architecture(variant),
        "upstream_config": _jsonable(cfg),
        "weights": {
            "file": "weights.safetensors",
            "form": "training (RepVGG branches + BatchNorm statistics, no num_batches_tracked)",
            "key_prefix": prefix,
            "head_key_prefix": "patch_head." if head_meta else None,
            "num_tensors": len(sd),
        },
        "random_init": {
            "torch_manual_seed": seed,
            "affine_generator_seed": seed + 1000,
            "conditioning": CONDITIONING,
            "bn_calibration": "skimage.data camera, astronaut, coffee, chelsea, coins, rocket, moon, "
                              "brick; grayscale, centre crop, resized, one train-mode batch, "
                              "momentum=None",
        },
        "image0": {"file": "image0.png", "height": size0[0], "width": size0[1]},
        "image1": {"file": "image1.png", "height": size1[0], "width": size1[1]},
        "input": "float32 = png_uint8 / 255, shape [1,1,H,W], no other normalisation",
        "coarse_grid0": list(first[0]["hw0_c"]), "coarse_grid1": list(first[0]["hw1_c"]),
        "pair": pair_info,
        "reference": "CPU fp32 forward of the deploy form (upstream reparameter()) of the weights",
        "modes": mode_meta,
        "head": head_meta,
        "similarity": ("S = (f0/sqrt(C)) @ (f1/sqrt(C))^T / dsmax_temperature" if head_meta is None else
                       "S = ((f0/sqrt(C)) @ (f1/sqrt(C))^T + (lambda*lambda) * (q0 @ q1^T)) / "
                       "dsmax_temperature"),
        "conventions": {
            "feat_c": "coarse transformer outputs, [L, C] row-major over the coarse grid "
                      "(l = y*w_c + x), before any /sqrt(C) scaling",
            "mkpts_c": "coarse points before fine matching: 8 * (i % w_c, i // w_c), (x, y)",
            "mkpts_f": "final points, (x, y), 'pixel index - 3.5' frame of the input",
            "idx_l / idx_r": "stage-1 argmax: image-0 window pixel l (0..63) and image-1 inner "
                             "8x8 pixel (0..63), idx = argmax over the 64*64 P matrix",
            "debug": "*_0.npy: image 0 only; backbone maps [C, H, W]; coarse_layer{k}_0 [L, C] "
                     "output of transformer layer k; rope_{cos,sin}_0 [Hq, Wq, C] float16 "
                     "tables of the first self layer sliced to image 0's aggregated grid",
        },
        "debug_dumps": dumped,
        "files": files,
        "versions": versions(),
        "torch_threads": threads,
        "generator": "python -m matchgs_train.tools.make_parity_fixtures",
    }
    with open(os.path.join(case_dir, "meta.json"), "w") as fh:
        json.dump(meta, fh, indent=1, sort_keys=False)
        fh.write("\n")
    print(f"  {name}: {dir_size(case_dir) / 1e3:.1f} kB in {time.time() - t0:.1f} s -> {case_dir}")
    return case_dir


def verify_case(case_dir):
    """Self-containedness check: a fresh model of the same architecture (no random init used),
    strictly loaded from weights.safetensors, reproduces the stored reference outputs."""
    from safetensors.torch import load_file
    from PIL import Image
    with open(os.path.join(case_dir, "meta.json")) as fh:
        meta = json.load(fh)
    model = build_model(meta["variant"], 0, calibrate=False, conditioning=None)
    h = meta["head"]
    if h:
        attach_head(model, PatchEmbeddingHead(h["d_model"], h["d2"], h["d3"], h["embed_dim"], h["out_dim"]))
    sd = load_file(os.path.join(case_dir, "weights.safetensors"))
    model.load_state_dict(sd, strict=True)  # upstream LoFTR.load_state_dict strips "matcher."
    deploy = deploy_form(model)
    img0 = np.asarray(Image.open(os.path.join(case_dir, "image0.png")))
    img1 = np.asarray(Image.open(os.path.join(case_dir, "image1.png")))
    for mode, mm in meta["modes"].items():
        data, rec = run_mode(deploy, img0, img1, mm)
        for key in ("i_ids", "j_ids", "mkpts0_f", "mkpts1_f", "mconf"):
            want = np.load(os.path.join(case_dir, mode, key + ".npy"))
            got = data[key].numpy()
            if want.shape != got.shape or not np.allclose(want, got, rtol=1e-5, atol=1e-5):
                raise AssertionError(f"{case_dir}: {mode}/{key} not reproduced from the fixture weights")
    print(f"  verified {os.path.basename(case_dir)}: strict load of weights.safetensors reproduces all modes")


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    return x


def dir_size(path):
    total = 0
    for root, _, fs in os.walk(path):
        for f in fs:
            total += os.path.getsize(os.path.join(root, f))
    return total


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=os.path.join(REPO_ROOT, "fixtures", "parity"),
                    help="output root; each case goes to OUT/<case>/ (default: fixtures/parity)")
    ap.add_argument("--case", action="append", help=f"committed case(s) to make; default all: {', '.join(CASES)}")
    ap.add_argument("--variant", help="make one custom case of this variant instead (released, small_a, small_b)")
    ap.add_argument("--pair", default="motorcycle", help="custom case: motorcycle | homography")
    ap.add_argument("--source", default="camera", help="custom homography case: skimage.data image name")
    ap.add_argument("--size", default="224x160", help="custom case: WIDTHxHEIGHT, multiples of 32")
    ap.add_argument("--size1", help="custom homography case: image-1 WIDTHxHEIGHT if different")
    ap.add_argument("--seed", type=int, help="custom case: seed (default: the variant's)")
    ap.add_argument("--head", action="store_true", help="custom case: attach a default-size patch head (lambda 0.7)")
    ap.add_argument("--name", help="custom case: directory name")
    ap.add_argument("--opt-thr", type=float, help="custom case: opt-mode logit threshold (default: chosen from a gap)")
    ap.add_argument("--no-debug", action="store_true",
                    help="custom case: skip the layer-by-layer dumps and conf_matrix (stored by default)")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    ap.add_argument("--no-verify", action="store_true",
                    help="skip re-loading weights.safetensors into a fresh model to re-check the outputs")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    os.makedirs(args.out, exist_ok=True)

    if args.variant:
        size = parse_size(args.size)
        spec = dict(variant=args.variant, pair=args.pair, source=args.source, size=size,
                    opt_thr=args.opt_thr)
        if args.size1:
            spec["size1"] = parse_size(args.size1)
        if args.head:
            spec["head"] = dict(d2=128, d3=64, embed_dim=128, out_dim=128, lam=0.7, seed=7)
        if not args.no_debug:
            spec["debug"] = ("feats_x1_0", "feats_x2_0", "feats_c_0", "coarse_layers_0")
            spec["conf_matrix"] = ("full", "opt")
        name = args.name or f"{args.variant}_{args.pair}_{size[1]}x{size[0]}"
        d = make_case(name, spec, args.out, args.threads, args.seed, search_seeds=1)
        if not args.no_verify:
            verify_case(d)
    else:
        names = args.case or list(CASES)
        for n in names:
            if n not in CASES:
                sys.exit(f"error: unknown case {n!r}; known: {', '.join(CASES)}")
            d = make_case(n, CASES[n], args.out, args.threads)
            if not args.no_verify:
                verify_case(d)
    print(f"total size of {args.out}: {dir_size(args.out) / 1e6:.3f} MB")
    fixtures = os.path.join(REPO_ROOT, "fixtures")
    if os.path.isdir(fixtures):
        print(f"total size of {fixtures}: {dir_size(fixtures) / 1e6:.3f} MB")


if __name__ == "__main__":
    main()
