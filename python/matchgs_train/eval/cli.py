"""The command line of the evaluation protocols: ``python -m matchgs_train.evaluate --help``."""
from __future__ import annotations

import argparse
import json
import os
import sys
from typing import List, Optional, Sequence, Tuple

import cv2

from ..matchers import MgwMatcher, SiftMatcher, TorchMatcher
from .homography import HOMOGRAPHY_PHOTOS, HOMOGRAPHY_SEED
from .pose import STRECHA_SIZE
from .report import SetSpec, evaluate_all, json_safe, to_markdown

def _parse_size(s: str) -> Tuple[int, int]:
    try:
        w, h = (int(v) for v in s.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size {s!r}: expected WxH, e.g. 640x480")
    return w, h


def _build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m matchgs_train.evaluate",
        description="Evaluate matchers on the offline protocols (python/matchgs_train/EVAL.md).")
    ap.add_argument("--sift", action="store_true", help="OpenCV SIFT + ratio test 0.8")
    ap.add_argument("--torch", action="append", default=[], metavar="CKPT",
                    help="a matchgs_train checkpoint (matchgs_train.arch.load_for_inference); repeatable")
    ap.add_argument("--torch-offset", type=float, default=None,
                    help="override the torch model's output frame (default: its own, 3.5 for matchgs_train "
                         "checkpoints, 0 otherwise)")
    ap.add_argument("--torch-ref", action="append", default=[], metavar="VARIANT",
                    help="development: a random matchgs_train.reference.build_model(VARIANT) model (results meaningless)")
    ap.add_argument("--mgw", action="append", default=[], metavar="FILE", help="a .mgw file run by the Rust CLI; repeatable")
    ap.add_argument("--refine", default=None, metavar="R[,R...]",
                    help="the Rust CLI's photometric refinement for every --mgw: a patch radius or none; "
                         "a comma list runs each file once per value (default: the CLI's, radius 7)")
    ap.add_argument("--binary", default="target/release/matchgs", help="the matchgs binary (relative: cwd, then repo root)")
    ap.add_argument("--threads", type=int, default=None,
                    help="threads for torch, OpenCV and the Rust CLI (default: each library's own default)")
    ap.add_argument("--threshold", type=float, default=None,
                    help="coarse threshold for the torch and Rust matchers (default: the model's)")
    ap.add_argument("--sets", default="motorcycle,homography",
                    help="comma-separated: motorcycle, homography, dataset:DIR, strecha:SCENE_DIR "
                         "(default motorcycle,homography)")
    ap.add_argument("--photos", default=",".join(HOMOGRAPHY_PHOTOS), help="homography: skimage.data photo names")
    ap.add_argument("--pairs-per-photo", type=int, default=10, help="homography: pairs per photo (default 10)")
    ap.add_argument("--seed", type=int, default=HOMOGRAPHY_SEED, help=f"homography seed (default {HOMOGRAPHY_SEED})")
    ap.add_argument("--max-pairs", type=int, default=100, help="dataset: at most this many pairs, evenly spaced (0 = all)")
    ap.add_argument("--size", type=_parse_size, default=(640, 480), help="dataset: network size WxH (default 640x480)")
    ap.add_argument("--strecha-size", type=_parse_size, default=STRECHA_SIZE,
                    help="strecha: network size WxH (default 640x416, the protocol's)")
    ap.add_argument("--out", default=None, help="JSON report (everything, per-pair numbers included)")
    ap.add_argument("--markdown", default=None, help="markdown report (one table per set)")
    ap.add_argument("--quiet", action="store_true", help="no per-pair progress lines")
    return ap


def build_matchers(args) -> list:
    matchers = []
    if args.sift:
        matchers.append(SiftMatcher())
    if args.torch or args.torch_ref:
        import torch

        if args.threads:
            torch.set_num_threads(args.threads)
        for ck in args.torch:
            from ..arch import load_for_inference  # lazy: the trainer's module

            model = load_for_inference(ck)
            matchers.append(TorchMatcher(model, offset=args.torch_offset, threshold=args.threshold,
                                         name=f"torch:{os.path.basename(ck)}"))
        for v in args.torch_ref:
            from ..reference import build_model

            matchers.append(TorchMatcher(build_model(v), offset=args.torch_offset,
                                         threshold=args.threshold, name=f"torch-ref:{v}"))
    refines = [None] if args.refine is None else [v.strip() for v in args.refine.split(",") if v.strip()]
    for w in args.mgw:
        for r in refines:
            name = f"mgw:{os.path.basename(w)}" + ("" if r is None else f" refine={r}")
            matchers.append(MgwMatcher(w, binary=args.binary, threads=args.threads, threshold=args.threshold,
                                       refine=r, name=name))
    return matchers


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = _build_parser().parse_args(argv)
    if args.threads:
        cv2.setNumThreads(args.threads)
    try:
        matchers = build_matchers(args)
    except (FileNotFoundError, ImportError) as e:
        print(f"evaluate: error: {e}", file=sys.stderr)
        return 1
    if not matchers:
        print("evaluate: error: no matcher given (--sift, --torch CKPT, --mgw FILE)", file=sys.stderr)
        return 2
    sets: List[SetSpec] = []
    for s in (v.strip() for v in args.sets.split(",")):
        if not s:
            continue
        if s == "homography":
            sets.append((s, {"photos": tuple(p for p in args.photos.split(",") if p),
                             "pairs_per_photo": args.pairs_per_photo, "seed": args.seed}))
        elif s.startswith("dataset:"):
            sets.append((s, {"max_pairs": args.max_pairs or None, "size": args.size}))
        elif s.startswith("strecha:"):
            sets.append((s, {"size": args.strecha_size}))
        elif s == "motorcycle":
            sets.append(s)
        else:
            print(f"evaluate: error: unknown set {s!r} (motorcycle, homography, dataset:DIR, strecha:DIR)",
                  file=sys.stderr)
            return 2
    report = evaluate_all(matchers, sets, verbose=not args.quiet)
    report["meta"]["argv"] = list(sys.argv if argv is None else argv)
    md = to_markdown(report)
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w") as f:
            json.dump(json_safe(report), f, indent=1, allow_nan=False)
    if args.markdown:
        os.makedirs(os.path.dirname(os.path.abspath(args.markdown)), exist_ok=True)
        with open(args.markdown, "w") as f:
            f.write(md)
    print(md)
    return 0
