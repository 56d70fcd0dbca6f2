#!/usr/bin/env python3
"""Export a PyTorch checkpoint's state dict to safetensors, for `matchgs convert`.

    python/export_state_dict.py eloftr_outdoor.ckpt eloftr_outdoor.safetensors

Accepts a PyTorch Lightning checkpoint ({"state_dict": {...}, ...}), a {"model": {...}} /
{"model_state_dict": {...}} wrapper, or a plain state dict (.ckpt / .pth / .pt). Drops every
``num_batches_tracked`` key, keeps key names exactly as they are (the ``matcher.`` prefix of
Lightning checkpoints is handled by the Rust converter), writes floating-point tensors as
contiguous float32 and leaves other dtypes as they are.
"""
from __future__ import annotations

import argparse
import os
import sys


def fail(msg: str) -> "None":
    print(f"export_state_dict: error: {msg}", file=sys.stderr)
    sys.exit(1)


class _Stub:
    """Stands in for a class the checkpoint pickled but that is not importable here (yacs
    CfgNode, a training script's own classes...): only the tensors are needed."""

    def __init__(self, *args, **kwargs):
        pass

    def __setstate__(self, state):
        pass


def _lenient_pickle_module():
    import pickle
    import types

    class Unpickler(pickle.Unpickler):
        def find_class(self, module, name):
            try:
                return super().find_class(module, name)
            except (ImportError, AttributeError):
                return type(name, (_Stub,), {"__module__": module})

    mod = types.ModuleType("lenient_pickle")
    mod.__dict__.update({k: getattr(pickle, k) for k in dir(pickle) if not k.startswith("__")})
    mod.Unpickler = Unpickler
    return mod


def _one_line(e: Exception) -> str:
    text = str(e).strip()
    return f"{type(e).__name__}: {text.splitlines()[0] if text else ''}"


def load_checkpoint(path: str):
    import torch
    if not os.path.isfile(path):
        fail(f"{path}: no such file")
    # weights_only=True first (safe, enough for plain state dicts); Lightning checkpoints carry
    # other pickled objects (hyper-parameters, callbacks) that need weights_only=False, and
    # possibly classes that are not importable here (replaced by stubs on the last try).
    attempts = (dict(weights_only=True), dict(weights_only=False),
                dict(weights_only=False, pickle_module=_lenient_pickle_module()))
    last = None
    for kw in attempts:
        try:
            return torch.load(path, map_location="cpu", **kw)
        except Exception as e:  # noqa: BLE001 - reported on one line below
            last = e
    fail(f"{path}: not a readable PyTorch checkpoint ({_one_line(last)})")


def extract_state_dict(obj, path: str):
    import torch
    if isinstance(obj, dict):
        for key in ("state_dict", "model_state_dict", "model"):
            inner = obj.get(key)
            if isinstance(inner, dict) and inner and all(isinstance(v, torch.Tensor) for v in inner.values()):
                return inner
        if obj and all(isinstance(v, torch.Tensor) for v in obj.values()):
            return obj
        tensors = {k: v for k, v in obj.items() if isinstance(v, torch.Tensor)}
        if tensors and len(tensors) == len(obj):
            return tensors
    elif hasattr(obj, "state_dict") and callable(obj.state_dict):  # a pickled nn.Module
        return obj.state_dict()
    fail(f"{path}: no state dict found (expected a Lightning checkpoint with 'state_dict', "
         f"or a mapping of names to tensors)")


def convert(sd):
    import torch
    out = {}
    dropped = 0
    for k, v in sd.items():
        if k.endswith("num_batches_tracked"):
            dropped += 1
            continue
        t = v.detach().cpu()
        if t.is_floating_point():
            t = t.to(torch.float32)
        out[k] = t.contiguous().clone()  # clone: no shared storage (safetensors refuses aliases)
    return out, dropped


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("ckpt", help="input .ckpt / .pth / .pt")
    ap.add_argument("out", help="output .safetensors")
    args = ap.parse_args()
    try:
        import torch  # noqa: F401
        from safetensors.torch import save_file
    except ImportError as e:
        fail(f"{e.name} is not installed (see python/README.md for the reference venv)")
    obj = load_checkpoint(args.ckpt)
    sd = extract_state_dict(obj, args.ckpt)
    out, dropped = convert(sd)
    if not out:
        fail(f"{args.ckpt}: the state dict is empty")
    try:
        save_file(out, args.out, metadata={"format": "pt"})
    except Exception as e:  # noqa: BLE001
        fail(f"{args.out}: cannot write ({type(e).__name__}: {e})")
    n = sum(t.numel() for t in out.values())
    print(f"{args.out}: {len(out)} tensors, {n} values ({dropped} num_batches_tracked dropped)")


if __name__ == "__main__":
    main()
