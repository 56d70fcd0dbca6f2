#!/usr/bin/env python3
"""Export a PyTorch checkpoint's state dict to safetensors, for `matchgs convert`.

    python -m matchgs_train.tools.export_state_dict eloftr_outdoor.ckpt eloftr_outdoor.safetensors

Accepts a PyTorch Lightning checkpoint ({"state_dict": {...}, ...}), a {"model": {...}} /
{"model_state_dict": {...}} wrapper, or a plain state dict (.ckpt / .pth / .pt). Drops every
``num_batches_tracked`` key, keeps key names exactly as they are (the ``matcher.`` prefix of
Lightning checkpoints is handled by the Rust converter), writes floating-point tensors as
contiguous float32 and leaves other dtypes as they are.

Hyperparameters that tensor shapes cannot show (head count, layer order, aggregation and RoPE
sizes, thresholds, the output frame...) go into the safetensors metadata as JSON under
``matchgs.config``, which `matchgs convert` reads: from the checkpoint's Lightning
``hyper_parameters`` or a config saved beside the state dict, from ``--config FILE.json``, and
from explicit arguments (``--nhead``, ``--layers``, ``--agg-size1``, ``--npe``,
``--output-offset``), later ones winning. What none of them gives, `convert` assumes and says so.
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


# The safetensors metadata key `matchgs convert` reads the configuration from (JSON).
CONFIG_KEY = "matchgs.config"
# Upstream's lower-case LoFTR config entries that tensor shapes cannot show, and our `matchgs`
# section (what upstream has no key for). Anything else in a found config is left out.
# LoFTR's own (the original architecture): ``coarse.temp_bug_fix``, the ``fine`` transformer,
# ``match_coarse.match_type`` and the top-level ``fine_window_size`` (TOP).
KNOWN = {
    "coarse": ("nhead", "layer_names", "agg_size0", "agg_size1", "rope", "npe", "temp_bug_fix"),
    "fine": ("nhead", "layer_names"),
    "match_coarse": ("thr", "border_rm", "dsmax_temperature", "match_type"),
    "match_fine": ("local_regress_temperature", "local_regress_slicedim"),
    "matchgs": ("fine_centred_window", "fine_mutual_pick", "head_d2", "output_offset", "opt_threshold"),
}
TOP = ("fine_window_size",)


def _lower(obj):
    """A config tree with lower-case keys (yacs CfgNodes are dicts with upper-case keys)."""
    if isinstance(obj, dict):
        return {str(k).lower(): _lower(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_lower(v) for v in obj]
    return obj


def find_config(obj):
    """The LoFTR configuration a checkpoint carries, lower-cased, or None: Lightning's
    ``hyper_parameters`` (upstream stores its yacs config there, possibly under ``config``), or a
    config dict saved beside the state dict (``config`` / ``cfg``). Upstream's layout nests the
    matcher's settings under ``loftr``."""
    if not isinstance(obj, dict):
        return None
    for key in ("hyper_parameters", "config", "cfg"):
        cand = obj.get(key)
        if not isinstance(cand, dict):
            continue
        cand = _lower(cand)
        for inner in ("config", "cfg"):
            if isinstance(cand.get(inner), dict):
                cand = cand[inner]
        cand = cand.get("loftr", cand)
        if any(sec in cand for sec in KNOWN):
            return cand
    return None


def select(config):
    """The entries of ``config`` that `matchgs convert` reads (see KNOWN)."""
    out = {k: config[k] for k in TOP if k in config and not isinstance(config[k], dict)}
    for sec, keys in KNOWN.items():
        got = {k: config[sec][k] for k in keys if isinstance(config.get(sec), dict) and k in config[sec]}
        if got:
            out[sec] = got
    return out


def overrides(args):
    """The explicit hyperparameter arguments, as a config tree."""
    c = {}
    put = lambda sec, k, v: c.setdefault(sec, {}).__setitem__(k, v) if v is not None else None  # noqa: E731
    put("coarse", "nhead", args.nhead)
    put("coarse", "layer_names", args.layers.split(",") if args.layers else None)
    put("coarse", "agg_size1", args.agg_size1)
    put("coarse", "npe", [int(v) for v in args.npe.split(",")] if args.npe else None)
    put("matchgs", "output_offset", args.output_offset)
    return c


def merge(base, extra):
    out = {sec: dict(v) if isinstance(v, dict) else v for sec, v in base.items()}
    for sec, v in extra.items():
        out.setdefault(sec, {}).update(v)
    return out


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


def json_line(config):
    import json
    return json.dumps(config, sort_keys=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("ckpt", help="input .ckpt / .pth / .pt")
    ap.add_argument("out", help="output .safetensors")
    ap.add_argument("--config", help="a JSON file with the model's configuration (upstream's LoFTR config, "
                                     "upper- or lower-case, optionally under 'loftr'), if the checkpoint has none")
    ap.add_argument("--nhead", type=int, help="attention heads (overrides the found config)")
    ap.add_argument("--layers", help="coarse layer order, e.g. self,cross,self,cross")
    ap.add_argument("--agg-size1", type=int, help="key/value aggregation size")
    ap.add_argument("--npe", help="RoPE rescaling train_h,train_w,test_h,test_w")
    ap.add_argument("--output-offset", type=float, help="the model's output frame (0 upstream-trained, 3.5 matchgs_train)")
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
    found = find_config(obj)
    if args.config:
        import json
        try:
            with open(args.config) as f:
                found = find_config({"config": json.load(f)})
        except (OSError, ValueError) as e:
            fail(f"--config {args.config}: {e}")
        if found is None:
            fail(f"--config {args.config}: no LoFTR configuration in it (coarse / match_coarse / match_fine)")
    config = merge(select(found or {}), overrides(args))
    metadata = {"format": "pt"}
    if config:
        metadata[CONFIG_KEY] = json_line(config)
    if config:
        source = "--config" if args.config else "the checkpoint" if found else "the arguments"
        print(f"{args.out}: configuration from {source}: {json_line(config)}")
    else:
        print(f"{args.out}: no configuration found; matchgs convert will assume upstream's defaults and "
              f"say so (pass --config or --nhead ... to record them)")
    try:
        save_file(out, args.out, metadata=metadata)
    except Exception as e:  # noqa: BLE001
        fail(f"{args.out}: cannot write ({type(e).__name__}: {e})")
    n = sum(t.numel() for t in out.values())
    print(f"{args.out}: {len(out)} tensors, {n} values ({dropped} num_batches_tracked dropped)")


if __name__ == "__main__":
    main()
