"""Fixtures of the photometric refinement (``core/src/refine.rs``) from its numpy twin
(``matchgs_train.refine``): the default model's PyTorch matches on the Motorcycle fixture pair
(``fixtures/default_model/motorcycle_352x256``, moved to pixel positions), refined at radius 7
and 3, and the same matches with a deterministic 1.5 px perturbation of the image-1 points.

    python -m matchgs_train.tools.make_refine_fixtures   # writes fixtures/refine/ (numpy only)
"""
from __future__ import annotations

import argparse
import json
import os

import cv2
import numpy as np

from .. import REPO_ROOT
from ..arch import OUTPUT_OFFSET
from ..refine import refine

PAIR = "fixtures/default_model/motorcycle_352x256"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=os.path.join(REPO_ROOT, "fixtures/refine"))
    a = ap.parse_args(argv)
    src = os.path.join(REPO_ROOT, PAIR)
    img0 = cv2.imread(os.path.join(src, "image0.png"), cv2.IMREAD_GRAYSCALE)
    img1 = cv2.imread(os.path.join(src, "image1.png"), cv2.IMREAD_GRAYSCALE)
    k0 = np.load(os.path.join(src, "full/mkpts0_f.npy")).astype(np.float64) + OUTPUT_OFFSET
    k1 = np.load(os.path.join(src, "full/mkpts1_f.npy")).astype(np.float64) + OUTPUT_OFFSET
    rng = np.random.default_rng(0)
    shaken = k1 + rng.uniform(-1.5, 1.5, k1.shape)
    f32 = lambda v: v.astype(np.float32).astype(np.float64)  # noqa: E731  (the Rust side reads f32)
    k0, k1, shaken = f32(k0), f32(k1), f32(shaken)
    os.makedirs(a.out, exist_ok=True)
    cases = {}
    for name, start, radius in (("r7", k1, 7), ("r3", k1, 3), ("r7_shaken", shaken, 7)):
        new, moved = refine(img0, img1, k0, start, radius)
        np.save(os.path.join(a.out, f"{name}_start.npy"), start.astype(np.float32))
        np.save(os.path.join(a.out, f"{name}_refined.npy"), new.astype(np.float32))
        np.save(os.path.join(a.out, f"{name}_moved.npy"), moved.astype(np.uint8))
        cases[name] = dict(radius=radius, matches=int(len(k0)), moved=int(moved.sum()))
    np.save(os.path.join(a.out, "k0.npy"), k0.astype(np.float32))
    with open(os.path.join(a.out, "meta.json"), "w") as f:
        json.dump(dict(pair=PAIR, iterations=8, max_shift=2.0, cases=cases), f, indent=1)
    print(json.dumps(cases))


if __name__ == "__main__":
    main()
