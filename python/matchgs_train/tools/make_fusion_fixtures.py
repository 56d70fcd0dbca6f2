"""RepVGG fusion fixtures: training-form backbone tensors and upstream's fused result.

    python -m matchgs_train.tools.make_fusion_fixtures               # small_a -> fixtures/fusion/
    python -m matchgs_train.tools.make_fusion_fixtures --variant small_b
    python -m matchgs_train.tools.make_fusion_fixtures --variant released --out /tmp/fusion_full --all-keys

Writes OUT/<variant>_train.safetensors: the training-form tensors (RepVGG 3x3 / 1x1 / identity
branches with their BatchNorm weight, bias, running_mean, running_var; no num_batches_tracked)
of every ``backbone.*`` key, or of the whole model with --all-keys, with the variant's key prefix
("matcher." for small_b, none otherwise). And OUT/<variant>_deploy_ref.safetensors: exactly the
``backbone.*.rbr_reparam.weight`` / ``.bias`` tensors (f32, no prefix) that upstream
``reparameter()`` produced from them on CPU.
"""
from __future__ import annotations

import argparse
import os

import torch

from .. import REPO_ROOT
from ..reference import DEFAULT_SEED, KEY_PREFIX, VARIANTS, build_model, deploy_form, state_dict_training_form


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--variant", default="small_a", choices=sorted(VARIANTS))
    ap.add_argument("--out", default=os.path.join(REPO_ROOT, "fixtures", "fusion"))
    ap.add_argument("--seed", type=int, help="default: the variant's default seed (matchgs_train.reference.DEFAULT_SEED)")
    ap.add_argument("--all-keys", action="store_true",
                    help="write the whole training-form state dict, not only backbone.* (large for released)")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    from safetensors.torch import save_file

    seed = DEFAULT_SEED[args.variant] if args.seed is None else args.seed
    model = build_model(args.variant, seed)
    prefix = KEY_PREFIX[args.variant]
    train = state_dict_training_form(model)
    if not args.all_keys:
        train = {k: v for k, v in train.items() if k.startswith("backbone.")}
    train = {prefix + k: v for k, v in train.items()}

    deploy = deploy_form(model)
    ref = {k: v.detach().float().contiguous().clone() for k, v in deploy.state_dict().items()
           if k.startswith("backbone.") and ".rbr_reparam." in k}
    # every block fused, nothing left over
    assert not any(k.startswith("backbone.") and ".rbr_reparam." not in k for k in deploy.state_dict())
    n_blocks = len(ref) // 2

    os.makedirs(args.out, exist_ok=True)
    # One metadata entry only: safetensors writes a multi-entry __metadata__ in random order,
    # which would make the files differ from run to run. What they hold is in fixtures/README.md.
    meta = {"format": "pt"}
    tp = os.path.join(args.out, f"{args.variant}_train.safetensors")
    dp = os.path.join(args.out, f"{args.variant}_deploy_ref.safetensors")
    save_file(train, tp, metadata=meta)
    save_file(ref, dp, metadata=meta)
    for p in (tp, dp):
        os.chmod(p, 0o644)
    print(f"{tp}: {len(train)} tensors, {os.path.getsize(tp) / 1e3:.1f} kB (prefix {prefix!r})")
    print(f"{dp}: {len(ref)} tensors ({n_blocks} blocks), {os.path.getsize(dp) / 1e3:.1f} kB")


if __name__ == "__main__":
    main()
