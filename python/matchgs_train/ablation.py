"""The alignment ablation at our scale (paper Table III): the same data, steps and seed for
(a) no alignment (plain EfficientLoFTR architecture, no patch head), (b) the patch head with
InfoNCE over intra-scene negatives, (c) the same with cross-scene (whole-batch) negatives.

    python -m matchgs_train.ablation --out runs/ablation --data 'data/splat/scene_??' [--steps 800]

Each arm is an ordinary resumable training run (``OUT/<arm>``); re-running the command resumes
unfinished arms and skips finished ones, then evaluates every arm in one run (relative pose AUC on
the held-out splat scene, the paper's metric; the Motorcycle pair; held-out homographies) and
writes ``OUT/ablation.json`` and ``OUT/ablation.md``.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

ARMS = {
    "no-align": ["--arch", "robot-nohead", "--align", "none"],
    "intra-scene": ["--arch", "robot", "--align", "intra"],
    "cross-scene": ["--arch", "robot", "--align", "cross"],
}


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m matchgs_train.ablation", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="runs/ablation")
    p.add_argument("--data", action="append", default=[])
    p.add_argument("--steps", type=int, default=800)
    p.add_argument("--coarse-steps", type=int, default=250)
    p.add_argument("--threads", type=int, default=0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--eval-scene", default="data/splat/eval_scene")
    p.add_argument("--arms", default=",".join(ARMS))
    p.add_argument("--skip-eval", action="store_true")
    a = p.parse_args(argv)
    arms = a.arms.split(",")
    for arm in arms:
        run = os.path.join(a.out, arm)
        if os.path.exists(os.path.join(run, "final.pt")):
            continue
        cmd = [sys.executable, "-m", "matchgs_train.train", "--out", run, "--steps", str(a.steps),
               "--coarse-steps", str(a.coarse_steps), "--threads", str(a.threads), "--seed", str(a.seed),
               "--quiet"] + sum((["--data", d] for d in a.data), []) + ARMS[arm]
        print("+", " ".join(cmd), flush=True)
        subprocess.run(cmd, check=True)
    if a.skip_eval:
        return
    from .arch import load_for_inference
    from .eval import evaluate_all, json_safe, to_markdown
    from .matchers import TorchMatcher
    matchers = [TorchMatcher(load_for_inference(os.path.join(a.out, arm, "final.pt")), name=arm) for arm in arms]
    sets = [(f"dataset:{a.eval_scene}", {"max_pairs": 0}), "motorcycle", "homography"]
    rep = evaluate_all(matchers, sets)
    rep["ablation"] = dict(steps=a.steps, coarse_steps=a.coarse_steps, seed=a.seed, data=a.data)
    with open(os.path.join(a.out, "ablation.json"), "w") as f:
        json.dump(json_safe(rep), f, indent=1)
    with open(os.path.join(a.out, "ablation.md"), "w") as f:
        f.write(to_markdown(rep))
    print(to_markdown(rep))


if __name__ == "__main__":
    main()
