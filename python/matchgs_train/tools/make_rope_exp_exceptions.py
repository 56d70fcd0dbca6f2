"""Regenerates `EXP_EXCEPTIONS` in core/src/rope.rs: the RoPE frequency arguments where the
reference's f32 `torch.exp` is not the correctly rounded exponential.

Upstream builds its RoPE frequencies as
    torch.exp(torch.arange(0, d // 4).float() * (-math.log(10000.0) / (d // 4)))
and (with MKL on x86) about 1 % of those values are one ulp off the correctly rounded result;
after the f16 rounding of the tables that flips many entries. The Rust side computes the
correctly rounded value and applies these recorded one-ulp corrections.

    ~/.venvs/ref/bin/python -m matchgs_train.tools.make_rope_exp_exceptions           # prints the Rust array
    ~/.venvs/ref/bin/python -m matchgs_train.tools.make_rope_exp_exceptions --check   # compares with rope.rs

Entries are `(d/4) << 16 | f << 1 | up` (up = 1: the reference is one ulp above), sorted, for
every d_model in 4..=1024 that is a multiple of 4. The table depends on the torch build (tested:
torch 2.15.0, MKL 2024.2, AVX-512); regenerate it when the reference changes.
"""
import argparse
import math
import os
import re
import sys

import numpy as np
import torch

from .. import REPO_ROOT


def exceptions():
    out = []
    for d in range(4, 1025, 4):
        n = d // 4
        args = torch.arange(0, n).float() * (-math.log(10000.0) / n)
        ref = torch.exp(args).numpy().view(np.uint32)
        # Correctly rounded: exp in f64 of the exact f32 argument, rounded to f32.
        cr = np.exp(args.numpy().astype(np.float64)).astype(np.float32).view(np.uint32)
        for f in range(n):
            diff = int(ref[f]) - int(cr[f])
            if diff == 0:
                continue
            if abs(diff) != 1:
                sys.exit(f"d={d} f={f}: reference is {diff} ulps away; a one-ulp table cannot express it")
            out.append((n << 16) | (f << 1) | (1 if diff > 0 else 0))
    return sorted(out)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--check", action="store_true", help="compare with core/src/rope.rs instead of printing")
    a = ap.parse_args()
    table = exceptions()
    if a.check:
        src = open(os.path.join(REPO_ROOT, "core", "src", "rope.rs")).read()
        body = src.split("pub const EXP_EXCEPTIONS")[1].split("];")[0]
        committed = [int(x, 16) for x in re.findall(r"0x[0-9a-fA-F]+", body)]
        if committed != table:
            sys.exit(f"rope.rs has {len(committed)} entries, this reference gives {len(table)}: regenerate")
        print(f"rope.rs EXP_EXCEPTIONS matches this reference ({len(table)} entries)")
        return
    print(f"pub const EXP_EXCEPTIONS: [u32; {len(table)}] = [")
    for k in range(0, len(table), 9):
        print("    " + " ".join(f"0x{v:08x}," for v in table[k:k + 9]))
    print("];")


if __name__ == "__main__":
    main()
