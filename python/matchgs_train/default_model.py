"""Reproduce the shipped default model in one command (resumable):

    PYTHONPATH=python python -m matchgs_train.default_model

runs, each step skipped when its output exists and resumed when interrupted:

1. ``prepare``: ten procedural splat scenes (320x256) and the held-out evaluation scene, with
   ``target/release/matchgs datagen`` (build it first: ``cargo build --release -p matchgs``);
2. ``train``, stage 1: the base recipe (coarse, then coarse + fine, with the patch-voxel
   alignment) into ``runs/default`` (about 75 min at one thread of this 2-core machine), exported
   to ``runs/default/base.mgw``;
3. ``train``, stage 2: the fine FPN alone (``--train fine``) on photo homographies, from that
   file, in two runs: ``runs/default_fine1`` (1,100 steps of a 2,000-step schedule) and
   ``runs/default_fine2`` (the long one, started from the first one's step-1100 checkpoint);
4. ``export``: ``models/matchgs_default.mgw`` and ``_int8.mgw`` and the parity fixture;
5. ``evaluate``: the README table (SIFT, PyTorch, Rust f32 and int8, in one run) into
   ``runs/default_fine2/eval.{json,md}``.

Stop it at any time; the same command continues where it stopped.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys

import torch

# The exact training options of models/matchgs_default.mgw (models/README.md). Stage 1 predates the
# centred stage-2 window, so it trains with upstream's (``robot-upstream-window``).
BASE = ["--data", "data/splat/scene_??", "--steps", "2600", "--coarse-steps", "800",
        "--arch", "robot-upstream-window", "--align", "intra", "--size", "320x256", "--seed", "0"]
FINE = ["--train", "fine", "--align", "none", "--coarse-steps", "0", "--size", "320x256"]
FINE1 = FINE + ["--steps", "2000", "--until", "1100", "--warmup", "50", "--lr", "5e-4", "--seed", "1"]
FINE2 = FINE + ["--steps", "4000", "--warmup", "20", "--lr", "5e-4", "--seed", "3", "--fine-matches", "192"]


def step(args):
    print("+ " + " ".join(args), flush=True)
    done = subprocess.run([sys.executable, "-m"] + args).returncode
    if done not in (0, 3):  # 3: stopped on purpose (--until), resumable
        sys.exit(done)


def checkpoint_step(run: str) -> int:
    path = os.path.join(run, "checkpoint.pt")
    return torch.load(path, map_location="cpu", weights_only=False)["step"] if os.path.exists(path) else 0


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m matchgs_train.default_model", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", default="runs", help="folder of the three training runs")
    p.add_argument("--threads", type=int, default=1, help="training threads (the shipped runs used 1)")
    p.add_argument("--models", default="models")
    p.add_argument("--binary", default="target/release/matchgs")
    a = p.parse_args(argv)
    base, fine1, fine2 = (os.path.join(a.runs, n) for n in ("default", "default_fine1", "default_fine2"))
    threads = ["--threads", str(a.threads)]
    step(["matchgs_train.prepare", "--out", "data/splat"])
    if not os.path.exists(os.path.join(base, "final.pt")):
        step(["matchgs_train.train", "--out", base] + threads + BASE)
    base_mgw = os.path.join(base, "base.mgw")
    if not os.path.exists(base_mgw):
        from .arch import load_matcher
        from .export import to_mgw
        to_mgw(load_matcher(os.path.join(base, "final.pt")), base_mgw, binary=a.binary)
    if checkpoint_step(fine1) < 1100:
        step(["matchgs_train.train", "--out", fine1, "--init", base_mgw] + threads + FINE1)
    final = os.path.join(fine2, "final.pt")
    if not os.path.exists(final):
        step(["matchgs_train.train", "--out", fine2, "--init", os.path.join(fine1, "checkpoint.pt")]
             + threads + FINE2)
    step(["matchgs_train.export", final, "--models", a.models, "--fixture", "fixtures/default_model"])
    step(["matchgs_train.evaluate", "--sift", "--torch", final,
          "--mgw", os.path.join(a.models, "matchgs_default.mgw"),
          "--mgw", os.path.join(a.models, "matchgs_default_int8.mgw"),
          "--sets", "motorcycle,homography,dataset:data/splat/eval_scene", "--threads", "2",
          "--out", os.path.join(fine2, "eval.json"), "--markdown", os.path.join(fine2, "eval.md")])


if __name__ == "__main__":
    main()
