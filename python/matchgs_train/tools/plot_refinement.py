"""The refinement's effect in one picture: the cumulative share of matches within d px of their
ground-truth epipolar lines, SIFT against the default model with and without the photometric
refinement, on a Strecha scene (the pose protocol's pairs (i, i+1..3), or every ``--every``-th of them).

    python -m matchgs_train.tools.plot_refinement STRECHA_SCENE_DIR --out docs/img/refinement_epipolar.png
"""
from __future__ import annotations

import argparse
import os

import cv2
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ..eval.common import resize_u8, to_gray_u8  # noqa: E402
from ..eval.pose import STRECHA_SIZE, load_strecha, scale_intrinsics  # noqa: E402
from ..matchers import MgwMatcher, SiftMatcher  # noqa: E402
from ..metrics import epipolar_distance_px  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scene")
    ap.add_argument("--mgw", default="models/matchgs_default.mgw")
    ap.add_argument("--binary", default="target/release/matchgs")
    ap.add_argument("--every", type=int, default=1)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default="docs/img/refinement_epipolar.png")
    a = ap.parse_args(argv)
    paths, Ks, Ts = load_strecha(a.scene)
    pairs = [(i, j) for i in range(len(paths)) for j in range(i + 1, min(i + 4, len(paths)))][::a.every]
    w, h = STRECHA_SIZE
    matchers = {"SIFT": SiftMatcher(),
                "default model, network only (--refine none)": MgwMatcher(a.mgw, binary=a.binary, threads=a.threads,
                                                                          refine="none"),
                "default model, refined (the default)": MgwMatcher(a.mgw, binary=a.binary, threads=a.threads)}
    dist = {k: [] for k in matchers}
    for i, j in pairs:
        views = []
        for v in (i, j):
            g = to_gray_u8(cv2.cvtColor(cv2.imread(paths[v]), cv2.COLOR_BGR2RGB))
            views.append((resize_u8(g, w, h), scale_intrinsics(Ks[v], w / g.shape[1], h / g.shape[0])))
        T01 = Ts[j] @ np.linalg.inv(Ts[i])
        for name, m in matchers.items():
            k0, k1, _ = m.match(views[0][0], views[1][0])
            if len(k0):
                dist[name].append(epipolar_distance_px(k0, k1, T01, views[0][1], views[1][1]))
    d = np.linspace(0, 2, 201)
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=110)
    for (name, v), style in zip(dist.items(), ("k--", "C0:", "C0-")):
        v = np.concatenate(v) if v else np.zeros(0)
        ax.plot(d, [(v < x).mean() if len(v) else 0 for x in d], style,
                label=f"{name}: {len(v) / len(pairs):.0f} matches/pair, median of all {np.median(v):.2f} px")
    ax.set_xlabel("distance to the ground-truth epipolar line (px)")
    ax.set_ylabel("share of matches within")
    ax.set_title(f"{os.path.basename(os.path.normpath(a.scene))}, {len(pairs)} pairs at {w}x{h}")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7.5, loc="lower right")
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
    fig.savefig(a.out)
    print(a.out)


if __name__ == "__main__":
    main()
