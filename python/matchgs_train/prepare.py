"""Training and evaluation data from the splat data generator:
``python -m matchgs_train.prepare --out data/splat [--scenes 10]``.

Writes the training photographs (scikit-image, never the held-out ones) as textures, then for each
scene k: ``matchgs datagen synth`` (procedural room, seed k, 3-4 random textures, a random texture
scale) and ``matchgs datagen run`` (training views, novel views with the pre-rendering check,
pairs, Gaussian features) into ``OUT/scene_KK``. One held-out scene (``OUT/eval_scene``) uses
synth's default textures (coffee and chelsea, held out from training) at 640x480 for the
relative-pose evaluation. Finished scenes are skipped, so an interrupted run resumes.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys

import cv2
import numpy as np

from .data import TRAIN_PHOTOS, photo_rgb


def run(cmd):
    print("+", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)


def scene(binary, out, seed, textures, size, gaussians, views, texture_size, quiet=True):
    synth = out + "_synth"
    if not os.path.exists(os.path.join(out, "report.json")):
        cmd = [binary, "datagen", "synth", "--out", synth, "--gaussians", str(gaussians), "--views", str(views),
               "--width", str(size[0]), "--height", str(size[1]), "--seed", str(seed),
               "--texture-size", f"{texture_size:.3f}"]
        for t in textures:
            cmd += ["--texture", t]
        run(cmd)
        run([binary, "datagen", "run", "--scene", os.path.join(synth, "scene.ply"), "--cameras",
             os.path.join(synth, "cameras.json"), "--geometry", os.path.join(synth, "geometry.json"),
             "--out", out, "--seed", str(seed)] + (["--quiet"] if quiet else []))


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m matchgs_train.prepare", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="data/splat")
    p.add_argument("--scenes", type=int, default=10)
    p.add_argument("--size", default="320x256", help="training render size WxH")
    p.add_argument("--gaussians", type=int, default=300000)
    p.add_argument("--views", type=int, default=24)
    p.add_argument("--binary", default="target/release/matchgs")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-eval-scene", action="store_true")
    a = p.parse_args(argv)
    if not os.path.exists(a.binary):
        sys.exit(f"prepare: {a.binary} not found: run `cargo build --release -p matchgs` first")
    os.makedirs(a.out, exist_ok=True)
    tex_dir = os.path.join(a.out, "textures")
    os.makedirs(tex_dir, exist_ok=True)
    paths = []
    for name in TRAIN_PHOTOS:
        path = os.path.join(tex_dir, name + ".png")
        if not os.path.exists(path):
            cv2.imwrite(path, cv2.cvtColor(photo_rgb(name), cv2.COLOR_RGB2BGR))
        paths.append(path)
    size = tuple(int(v) for v in a.size.lower().split("x"))
    rng = np.random.default_rng(a.seed)
    for k in range(a.scenes):
        tex = [paths[i] for i in rng.choice(len(paths), int(rng.integers(3, 5)), replace=False)]
        scene(a.binary, os.path.join(a.out, f"scene_{k:02d}"), a.seed * 1000 + k, tex, size, a.gaussians,
              a.views, float(rng.uniform(1.2, 3.0)))
    if not a.no_eval_scene:
        scene(a.binary, os.path.join(a.out, "eval_scene"), 999_999, [], (640, 480), 400000, 16, 2.0)
    print(f"done: {a.scenes} training scenes in {a.out}/scene_*, evaluation scene {a.out}/eval_scene")


if __name__ == "__main__":
    main()
