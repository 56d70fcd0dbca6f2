#!/usr/bin/env python3
"""A/B timing of two `matchgs` builds on one pair, alternated, so that both see the same machine.

    python3 benches/compare/ab.py OLD_BIN NEW_BIN IMG0 IMG1 --weights M.mgw [--threads 1] [--rounds 7]

Each round runs both binaries once (the order alternates between rounds) as
`match IMG0 IMG1 --weights M --threads T --warmup 1 --json OUT` and reads the JSON's own
timings (`timings_ms`: each phase and `match`, warm, excluding process start and loading).
Prints the median of every timing for both builds and the ratio new / old, and fails if the two
builds found different matches (same count and coordinates expected: the comparison is only
meaningful for changes that keep the results).
"""
import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile


def run(binary, args, out):
    cmd = [binary, "match", args.img0, args.img1, "--weights", args.weights, "--threads", str(args.threads),
           "--warmup", "1", "--json", out]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    with open(out) as f:
        doc = json.load(f)
    return doc["timings_ms"], [(m["x0"], m["y0"], m["x1"], m["y1"]) for m in doc["matches"]]


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("old")
    ap.add_argument("new")
    ap.add_argument("img0")
    ap.add_argument("img1")
    ap.add_argument("--weights", required=True)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--rounds", type=int, default=7)
    args = ap.parse_args()
    times = {"old": [], "new": []}
    matches = {}
    with tempfile.TemporaryDirectory() as d:
        for r in range(args.rounds):
            order = ("old", "new") if r % 2 == 0 else ("new", "old")
            for which in order:
                t, m = run(getattr(args, which), args, os.path.join(d, f"{which}.json"))
                times[which].append(t)
                matches[which] = m
    if matches["old"] != matches["new"]:
        print(f"ab: the builds disagree: {len(matches['old'])} against {len(matches['new'])} matches", file=sys.stderr)
        return 1
    keys = [k for k in times["old"][0] if k not in ("load", "total")]
    print(f"{args.rounds} rounds, {args.threads} thread(s), {len(matches['new'])} identical matches")
    print(f"| timing (ms, median) | old | new | new / old |\n|---|---:|---:|---:|")
    for k in keys:
        a = statistics.median(t[k] for t in times["old"])
        b = statistics.median(t[k] for t in times["new"])
        print(f"| {k} | {a:.1f} | {b:.1f} | {b / a:.3f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
