"""Reproduce the shipped default model in one command (resumable):

    PYTHONPATH=python python -m matchgs_train.default_model

runs, each step skipped when its output exists and resumed when interrupted:

1. ``prepare``: ten procedural splat scenes (320x256) and the held-out evaluation scene, with
   ``target/release/matchgs datagen`` (build it first: ``cargo build --release -p matchgs``);
2. ``train``, stage 1: the base recipe (coarse, then coarse + fine, with the patch-voxel
   alignment) into ``runs/default`` (about 75 min at one thread of this 2-core machine), exported
   to ``runs/default/base.mgw``;
3. ``train``, stage 2, from that file: ``runs/default_fine1``, the fine FPN alone
   (``--train fine``) on photo homographies, 1,100 steps of a 2,000-step schedule (18 min);
4. ``train``, stage 3: ``runs/default_fine2``, everything (no alignment) on splat pairs and
   homographies, from stage 2's step-1100 checkpoint, 4,500 steps (about 57 min at two threads);
5. ``export``: ``models/matchgs_default.mgw`` and ``_int8.mgw`` and the parity fixture;
6. ``evaluate``: the README table (SIFT, PyTorch, Rust f32 and int8, in one run) into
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
FINE1 = ["--train", "fine", "--align", "none", "--steps", "2000", "--until", "1100", "--coarse-steps", "0",
         "--warmup", "50", "--lr", "5e-4", "--size", "320x256", "--seed", "1"]
FINE2 = ["--data", "data/splat/scene_??", "--train", "all", "--align", "none", "--steps", "4500",
         "--coarse-steps", "0", "--warmup", "20", "--lr", "3e-4", "--size", "320x256", "--seed", "3",
         "--fine-matches", "192", "--fine-w", "2"]
THREADS = {"base": 1, "fine1": 1, "fine2": 2}  # as the shipped runs used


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
    p.add_argument("--threads", type=int, default=0, help="training threads (default: as the shipped runs, "
                   "1 for stages 1 and 2, 2 for stage 3)")
    p.add_argument("--models", default="models")
    p.add_argument("--binary", default="target/release/matchgs")
    a = p.parse_args(argv)
    base, fine1, fine2 = (os.path.join(a.runs, n) for n in ("default", "default_fine1", "default_fine2"))
    threads = lambda stage: ["--threads", str(a.threads or THREADS[stage])]  # noqa: E731
    step(["matchgs_train.prepare", "--out", "data/splat"])
    if not os.path.exists(os.path.join(base, "final.pt")):
        step(["matchgs_train.train", "--out", base] + threads("base") + BASE)
    base_mgw = os.path.join(base, "base.mgw")
    if not os.path.exists(base_mgw):
        from .arch import load_matcher
        from .export import to_mgw
        to_mgw(load_matcher(os.path.join(base, "final.pt")), base_mgw, binary=a.binary)
    if checkpoint_step(fine1) < 1100:
        step(["matchgs_train.train", "--out", fine1, "--init", base_mgw] + threads("fine1") + FINE1)
    final = os.path.join(fine2, "final.pt")
    if not os.path.exists(final):
        step(["matchgs_train.train", "--out", fine2, "--init", os.path.join(fine1, "checkpoint.pt")]
             + threads("fine2") + FINE2)
    step(["matchgs_train.export", final, "--models", a.models, "--fixture", "fixtures/default_model"])
    step(["matchgs_train.evaluate", "--sift", "--torch", final,
          "--mgw", os.path.join(a.models, "matchgs_default.mgw"),
          "--mgw", os.path.join(a.models, "matchgs_default_int8.mgw"),
          "--sets", "motorcycle,homography,dataset:data/splat/eval_scene", "--threads", "2",
          "--out", os.path.join(fine2, "eval.json"), "--markdown", os.path.join(fine2, "eval.md")])


if __name__ == "__main__":
    main()
