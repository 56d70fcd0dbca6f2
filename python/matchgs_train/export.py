"""Trained checkpoint -> safetensors -> ``matchgs convert`` -> ``.mgw`` (f32, f16, int8), the
parity fixture the Rust tests compare against, and a parity report:

    python -m matchgs_train.export runs/default/final.pt --models models --name matchgs_default \
        --fixture fixtures/default_model

* ``MODELS/NAME.mgw`` (f32) and ``MODELS/NAME_int8.mgw`` (``--dtype int8``) are written by the
  Rust converter from the checkpoint's training-form state dict (RepVGG branches, head included);
  ``--f16`` also writes ``NAME_f16.mgw``.
* ``FIXTURE/<pair>/``: two small real pairs (the Motorcycle stereo pair and a homography of the
  held-out ``coffee`` photograph), the PyTorch model's matches on them (upstream ``LoFTR.forward``
  on the deploy form with the head attached, CPU f32, one thread) and the FNV-1a 64 fingerprint of the f32
  ``.mgw`` it was made for (``runtime/tests/default_model.rs`` checks both).
* The parity report (printed, and ``FIXTURE/parity.json``): Jaccard of the coarse match sets
  (cells (i, j) recovered exactly from the points) between PyTorch and ``matchgs match`` on every
  fixture pair and on the full-size 640x480 / 704x480 pairs, for f32 and the reduced precisions.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

import cv2
import numpy as np
import torch

from .arch import OUTPUT_OFFSET, load_matcher
from .tools.export_state_dict import CONFIG_KEY, json_line, select


def fnv1a64(path: str) -> str:
    """FNV-1a 64 of a file, hex: the model fingerprint the Rust test recomputes (no hash crate)."""
    h = 0xcbf29ce484222325
    for b in open(path, "rb").read():
        h = ((h ^ b) * 0x100000001b3) & 0xFFFFFFFFFFFFFFFF
    return f"{h:016x}"


def fixture_pairs():
    """(name, image0 u8, image1 u8): small, real, not used in training."""
    import skimage.data
    from .eval import homography_pair, pair_rng
    left, right, _ = skimage.data.stereo_motorcycle()
    g = lambda im: cv2.cvtColor(im, cv2.COLOR_RGB2GRAY)  # noqa: E731
    moto = [cv2.resize(g(im), (352, 256), interpolation=cv2.INTER_AREA) for im in (left, right)]
    h0, h1, _ = homography_pair("coffee", pair_rng(7, "coffee", 0), size=(320, 256))
    return [("motorcycle_352x256", moto[0], moto[1]), ("coffee_homography_320x256", h0, h1)]


def full_pairs():
    import skimage.data
    from .eval import homography_pair, pair_rng
    left, right, _ = skimage.data.stereo_motorcycle()
    g = lambda im: cv2.cvtColor(im, cv2.COLOR_RGB2GRAY)  # noqa: E731
    moto = [cv2.resize(g(im), (704, 480), interpolation=cv2.INTER_AREA) for im in (left, right)]
    h0, h1, _ = homography_pair("rocket", pair_rng(7, "rocket", 0))
    return [("motorcycle_704x480", moto[0], moto[1]), ("rocket_homography_640x480", h0, h1)]


def torch_matches(model, im0, im1):
    t = lambda im: torch.from_numpy(im.astype(np.float32) / 255.0)[None, None]  # noqa: E731
    data = {"image0": t(im0), "image1": t(im1)}
    with torch.no_grad():
        model(data)
    return {k: data[k].cpu().numpy() for k in ("mkpts0_f", "mkpts1_f", "mconf", "i_ids", "j_ids")}


def cli_matches(binary, mgw, im0, im1, threads=1, offset=OUTPUT_OFFSET, threshold=None):
    """``matchgs match`` of the pair: points in the reference's raw frame (``offset`` below the
    reported pixel positions: the EfficientLoFTR models' 3.5, a LoFTR's 0) and the cells (i, j);
    ``threshold`` overrides the file's coarse threshold."""
    extra = [] if threshold is None else ["--threshold", repr(float(threshold))]
    with tempfile.TemporaryDirectory() as d:
        p0, p1, js = (os.path.join(d, n) for n in ("a.png", "b.png", "m.json"))
        cv2.imwrite(p0, im0)
        cv2.imwrite(p1, im1)
        subprocess.run([binary, "match", p0, p1, "--weights", mgw, "--resize", "none", "--refine", "none",
                        "--json", js, "--threads", str(threads), *extra], check=True, stdout=subprocess.DEVNULL)
        m = json.load(open(js))["matches"]
    # the CLI reports pixel positions; the reference's raw frame is `offset` below them
    k = np.array([[r["x0"], r["y0"], r["x1"], r["y1"]] for r in m], np.float64).reshape(-1, 4) - offset
    ij = np.array([[r["i"], r["j"]] for r in m], np.int64).reshape(-1, 2)
    return k, ij


def compare(ref, k, ij):
    """Jaccard of the coarse match sets (i, j) and, over the common matches, the median
    displacement of the fine points and the share within 1e-3 px."""
    a = {(int(i), int(j)): np.concatenate([p0, p1]) for i, j, p0, p1 in
         zip(ref["i_ids"], ref["j_ids"], ref["mkpts0_f"], ref["mkpts1_f"])}
    b = {(int(i), int(j)): p for (i, j), p in zip(ij, k)}
    common = set(a) & set(b)
    union = len(a) + len(b) - len(common)
    err = [np.abs(a[c] - b[c]).max() for c in common]
    disp = [max(np.linalg.norm(a[c][:2] - b[c][:2]), np.linalg.norm(a[c][2:] - b[c][2:])) for c in common]
    return dict(ref=len(a), ours=len(b), jaccard=len(common) / union if union else 1.0,
                median_disp=float(np.median(disp)) if disp else 0.0,
                within_1e3=float(np.mean(np.array(err) <= 1e-3)) if common else 1.0)


def convert_config(matcher) -> dict:
    """The configuration `matchgs convert` needs for ``matcher``, as its ``matchgs.config``
    metadata: the entries of the upstream config the model was built with that shapes cannot
    show (``tools.export_state_dict.select``, as for any other checkpoint), and our ``matchgs``
    section. A LoFTR model (``loftr_model.LoftrMatcher``) gives its own (upstream's LoFTR
    names, output offset 0)."""
    if hasattr(matcher, "convert_config"):
        return matcher.convert_config()
    out = select(matcher.loftr.config)
    ours = {"fine_centred_window": bool(matcher.centred), "fine_mutual_pick": bool(matcher.mutual_pick),
            "output_offset": OUTPUT_OFFSET, "opt_threshold": 25.0}
    if matcher.arch.get("head"):
        ours["head_d2"] = int(matcher.arch["head"]["d2"])
    out["matchgs"] = ours
    return out


def to_mgw(matcher, path: str, dtype: str = "f32", binary: str = "target/release/matchgs") -> None:
    """``matcher`` (a trainer ``Matcher``) -> safetensors with its configuration in the metadata
    -> ``matchgs convert --strict`` (nothing may be assumed) -> ``path``."""
    from safetensors.torch import save_file

    with tempfile.TemporaryDirectory() as d:
        st = os.path.join(d, "model.safetensors")
        save_file(matcher.export_state_dict(), st, metadata={CONFIG_KEY: json_line(convert_config(matcher))})
        subprocess.run([binary, "convert", st, path, "--dtype", dtype, "--strict"], check=True,
                       stdout=subprocess.DEVNULL)


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m matchgs_train.export", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoint")
    p.add_argument("--models", default="models")
    p.add_argument("--name", default="matchgs_default")
    p.add_argument("--fixture", default="", help="write the Rust parity fixture here")
    p.add_argument("--binary", default="target/release/matchgs")
    p.add_argument("--f16", action="store_true", help="also write NAME_f16.mgw")
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    if not os.path.exists(a.binary):
        sys.exit(f"export: {a.binary} not found: run `cargo build --release -p matchgs` first")
    matcher = load_matcher(a.checkpoint)
    model = matcher.inference_model()
    os.makedirs(a.models, exist_ok=True)
    outs = {"f32": os.path.join(a.models, a.name + ".mgw"), "int8": os.path.join(a.models, a.name + "_int8.mgw")}
    if a.f16:
        outs["f16"] = os.path.join(a.models, a.name + "_f16.mgw")
    for dtype, path in outs.items():
        to_mgw(matcher, path, dtype, a.binary)
    report = {"model": outs["f32"], "fnv1a64": fnv1a64(outs["f32"]), "bytes": os.path.getsize(outs["f32"]), "pairs": {}}
    pairs = fixture_pairs()
    for name, im0, im1 in pairs + full_pairs():
        ref = torch_matches(model, im0, im1)
        row = {}
        for dtype, path in outs.items():
            k, ij = cli_matches(a.binary, path, im0, im1, offset=getattr(model, "output_offset", OUTPUT_OFFSET))
            row[dtype] = compare(ref, k, ij)
        report["pairs"][name] = row
        print(f"{name:28} " + "  ".join(f"{k}: ref {v['ref']} ours {v['ours']} Jaccard {v['jaccard']:.4f} "
                                       f"median {v['median_disp']:.4f} px, within 1e-3 px {v['within_1e3']:.3f}"
                                       for k, v in row.items()), flush=True)
        if a.fixture and any(name == n for n, _, _ in pairs):
            case = os.path.join(a.fixture, name)
            os.makedirs(os.path.join(case, "full"), exist_ok=True)
            cv2.imwrite(os.path.join(case, "image0.png"), im0)
            cv2.imwrite(os.path.join(case, "image1.png"), im1)
            for k, v in ref.items():
                np.save(os.path.join(case, "full", k + ".npy"),
                        v.astype(np.int64) if k.endswith("ids") else v.astype(np.float32))
            thr = float(model.coarse_matching.thr)
            border = int(model.coarse_matching.border_rm)
            json.dump(dict(model=os.path.basename(outs["f32"]), fnv1a64=report["fnv1a64"], bytes=report["bytes"], threshold=thr,
                           border_rm=border, matches=int(len(ref["i_ids"])), checkpoint=a.checkpoint),
                      open(os.path.join(case, "meta.json"), "w"), indent=1)
    if a.fixture:
        json.dump(report, open(os.path.join(a.fixture, "parity.json"), "w"), indent=1)
    return report


if __name__ == "__main__":
    main()
