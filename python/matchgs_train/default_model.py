"""Reproduce the shipped default model in one command (resumable):

    PYTHONPATH=python python -m matchgs_train.default_model

runs, each step skipped when its output exists and resumed when interrupted:

1. ``prepare``: ten procedural splat scenes (320x256) and the held-out evaluation scene, with
   ``target/release/matchgs datagen`` (build it first: ``cargo build --release -p matchgs``);
2. ``train``: the recipe below into ``runs/default`` (about 80 min on 2 cores at one thread);
3. ``export``: ``models/matchgs_default.mgw`` and ``_int8.mgw`` and the parity fixture;
4. ``evaluate``: the README table (SIFT, PyTorch, Rust f32 and int8, in one run) into
   ``runs/default/eval.{json,md}``.

Stop it at any time; the same command continues where it stopped.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys

# The exact training options of models/matchgs_default.mgw (models/README.md).
RECIPE = ["--data", "data/splat/scene_??", "--steps", "2600", "--coarse-steps", "800", "--arch", "robot",
          "--align", "intra", "--size", "320x256", "--seed", "0"]


def step(args):
    print("+ " + " ".join(args), flush=True)
    subprocess.run([sys.executable, "-m"] + args, check=True)


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m matchgs_train.default_model", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", default="runs/default")
    p.add_argument("--threads", type=int, default=0, help="training threads (the shipped run used 1)")
    p.add_argument("--models", default="models")
    a = p.parse_args(argv)
    step(["matchgs_train.prepare", "--out", "data/splat"])
    if not os.path.exists(os.path.join(a.run, "final.pt")):
        step(["matchgs_train.train", "--out", a.run, "--threads", str(a.threads)] + RECIPE)
    step(["matchgs_train.export", os.path.join(a.run, "final.pt"), "--models", a.models,
          "--fixture", "fixtures/default_model"])
    step(["matchgs_train.evaluate", "--sift", "--torch", os.path.join(a.run, "final.pt"),
          "--mgw", os.path.join(a.models, "matchgs_default.mgw"),
          "--mgw", os.path.join(a.models, "matchgs_default_int8.mgw"),
          "--sets", "motorcycle,homography,dataset:data/splat/eval_scene", "--threads", "2",
          "--out", os.path.join(a.run, "eval.json"), "--markdown", os.path.join(a.run, "eval.md")])


if __name__ == "__main__":
    main()
