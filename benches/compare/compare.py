#!/usr/bin/env python3
"""Side-by-side speed and memory of MatchGS-rs, PyTorch EfficientLoFTR and ONNX Runtime, in one run.

    ~/.venvs/ref/bin/python benches/compare/compare.py [--size 640x480] [--threads 2] [--repeats 5]

Same seeded random weights of the released architecture (``matchgs_train.reference.build_model("released",
seed)``: upstream init, BatchNorm calibrated on real photographs, conditioned for matching) and the
same image pair (scikit-image's Middlebury Motorcycle stereo pair, grayscale, centre-cropped and
resized to ``--size``) for every engine:

* **PyTorch**: the upstream ``efficientloftr-inference`` model, CPU fp32, deploy form after
  ``reparameter()``, ``torch.set_num_threads(N)``. Run twice, in separate processes: the whole
  pipeline (``model(data)``) and the dense part alone (the same module as the ONNX export below),
  so that ONNX Runtime is compared with PyTorch on the same work.
* **ONNX Runtime**: the whole graph does not export (the legacy TorchScript exporter fails in
  ``FinePreprocess`` because traced shapes make the unfold stride a tensor; the dynamo exporter
  needs ``onnxscript``, which the reference venv does not have). The script tries it anyway, records
  why it failed, and exports **the dense part**: backbone + coarse transformer + coarse matching
  up to the per-row mutual-nearest decision (similarity, dual softmax, threshold, border,
  mutual-nearest masks, row max/argmax: every ``L0 x L1`` operation) + the fine FPN including
  upstream's final x2 upsampling to full resolution. Left out: ``torch.where`` over the 4800 row
  flags (done in numpy, untimed), the window unfold/gather and the two-stage fine matching
  (~1 GFLOP of ~436 at 640x480). ``intra_op_num_threads = N``, ``inter_op_num_threads = 1``.
* **Ours**: the same training-form weights exported to safetensors, ``matchgs convert`` to .mgw,
  then ``matchgs match IMG0 IMG1 --weights M.mgw --resize none --refine none --warmup 1 --json``
  on the same PNGs (``--refine none``: the network alone, like for like with the other engines;
  the photometric refinement after it adds about 7 % at 640x480 and is timed by ``cargo bench``),
  one process per run (``--ours-repeats``, default ``--repeats``). The time is the JSON's
  ``timings_ms.match`` (the ``match_pair`` call: no weight loading or image decoding), measured
  after ``--ours-warmup`` (default 1) untimed matches on the same workspace, as PyTorch and ONNX
  Runtime are measured after their warm-up round; ``--ours-warmup 0`` times a cold process
  (first-touch page faults of the workspace included, about 30 ms at 640x480); the dense part is
  the sum of its backbone, transformer, coarse_matching and fine_fpn phases. ``--threads`` is passed
  when ``matchgs match --help`` offers it; otherwise ours runs single-threaded, and the table says so.

Timing is interleaved: after loading, every engine runs once per round (``--warmup`` untimed rounds,
then ``--repeats`` timed ones), in an order that rotates each round, so that the load of other jobs
on a shared machine affects all engines alike; medians are reported.

Every engine runs in its own child process; its peak resident memory is that process's
``ru_maxrss`` (``os.wait4``), interpreter and libraries included (what a user would run). ONNX
Runtime's process imports only onnxruntime, numpy and PIL (the export runs in a separate process).

It also checks that ours and PyTorch did the same work: coarse match count and Jaccard of the
(i, j) sets, and the fine coordinates on the common matches; ONNX Runtime's coarse matches are
compared the same way. Results are printed and written as Markdown to ``benches/compare/RESULTS.md``
(``--results`` to change), with the machine, the date and the exact command.
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import shlex
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(os.path.dirname(HERE))
PY_DIR = os.path.join(REPO, "python")

# ------------------------------------------------------------------------------------------------
# Helpers shared by the parent and the workers
# ------------------------------------------------------------------------------------------------


def parse_size(s: str):
    """'WxH' -> (H, W); sides must be multiples of 32 (the model's aggregation needs it)."""
    try:
        w, h = (int(v) for v in s.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--size {s!r}: expected WxH, e.g. 640x480")
    if w < 32 or h < 32 or w % 32 or h % 32:
        raise argparse.ArgumentTypeError(f"--size {s!r}: both sides must be multiples of 32 (e.g. 640x480, 384x288)")
    return h, w


def write_json(path, obj):
    tmp = path + ".tmp"
    with open(tmp, "w") as fh:
        json.dump(obj, fh)
    os.replace(tmp, path)


def read_json(path):
    with open(path) as fh:
        return json.load(fh)


def load_png(path):
    import numpy as np
    from PIL import Image
    return np.asarray(Image.open(path))


def peak_rss_self_mb():
    import resource
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def silence_warnings():
    import warnings
    warnings.filterwarnings("ignore")


# ------------------------------------------------------------------------------------------------
# Workers (each runs in its own process: python compare.py --worker NAME --workdir DIR ...)
# ------------------------------------------------------------------------------------------------


def torch_model(workdir, threads, mgw=None):
    """The upstream model of the released architecture, strictly loaded from the training-form
    weights.safetensors, in deploy form (reparameter); with ``mgw``, the trained EfficientLoFTR of
    that file rebuilt in PyTorch (``matchgs_train.arch``: deploy form, head and fine-stage options
    of the file), its ``output_offset`` the file's."""
    import torch
    sys.path.insert(0, PY_DIR)
    from safetensors.torch import load_file
    from matchgs_train.reference import build_model, deploy_form
    torch.set_num_threads(threads)
    if mgw:
        from matchgs_train.arch import build_matcher, load_mgw_weights
        from matchgs_train.mgw import arch_of, read_mgw
        config, _ = read_mgw(mgw)
        arch = arch_of(config)
        h = arch.get("head")
        if h:  # the file knows d2 + d3 and d2 (head.d2); lambda is a parameter the load fills
            if not h.get("d2"):
                raise SystemExit(f"{mgw}: the patch head's d2 is not recorded (head.d2)")
            arch["head"] = dict(d2=h["d2"], d3=h["transformed"] - h["d2"], embed_dim=h["embed_dim"],
                                out_dim=h["out_dim"], lam=0.0)
        matcher = build_matcher(arch)
        load_mgw_weights(matcher, mgw)
        model = matcher.inference_model()
        model.output_offset = float(config.get("output.offset", 0.0))
        return model.eval()
    shell = build_model("released", 0, calibrate=False, conditioning=None)
    shell.load_state_dict(load_file(os.path.join(workdir, "weights.safetensors")), strict=True)
    model = deploy_form(shell)
    del shell
    return model.eval()


def dense_module(model, hw0_c, hw1_c):
    """The dense part of the upstream forward as one module (see the module docstring), written
    with upstream's own submodules and the operations of upstream ``LoFTR.forward`` and
    ``CoarseMatching`` (non-fp16 path): outputs the per-row mutual-nearest flag (uint8), the
    column of the row maximum, the confidence there, and the full-resolution fine features."""
    import torch
    import torch.nn as nn
    import torch.nn.functional as F

    class Dense(nn.Module):
        def __init__(self):
            super().__init__()
            self.m = model
            cm = model.coarse_matching
            self.thr, self.temperature, b = cm.thr, cm.temperature, cm.border_rm
            v0 = torch.zeros(hw0_c, dtype=torch.bool)
            v0[b:hw0_c[0] - b, b:hw0_c[1] - b] = True
            v1 = torch.zeros(hw1_c, dtype=torch.bool)
            v1[b:hw1_c[0] - b, b:hw1_c[1] - b] = True
            # mask_border(mask, b, False) as a constant [1, L0, L1] mask.
            self.register_buffer("valid", (v0.reshape(-1, 1) & v1.reshape(1, -1))[None], persistent=False)

        def forward(self, image0, image1):
            ret = self.m.backbone(torch.cat([image0, image1], 0))
            c0, c1 = ret["feats_c"].split(1)
            c0, c1 = self.m.loftr_coarse(c0, c1, None, None)
            n, C, hc, wc = c0.shape
            f0 = c0.flatten(2).transpose(1, 2)
            f1 = c1.flatten(2).transpose(1, 2)
            g0, g1 = f0 / C ** .5, f1 / C ** .5
            sim = torch.einsum("nlc,nsc->nls", g0, g1) / self.temperature
            conf = F.softmax(sim, 1) * F.softmax(sim, 2)
            mask = (conf > self.thr) & self.valid \
                & (conf == conf.max(dim=2, keepdim=True)[0]) & (conf == conf.max(dim=1, keepdim=True)[0])
            mask_v, all_j = mask.to(torch.uint8).max(dim=2)
            mconf = torch.gather(conf, 2, all_j[..., None])[..., 0]
            # Upstream scales the coarse features by 1/sqrt(C) before the fine FPN.
            fc = torch.cat([g0, g1], 0).transpose(1, 2).reshape(2, C, hc, wc)
            fine = self.m.fine_preprocess.inter_fpn(fc, ret["feats_x2"], ret["feats_x1"], 8)
            return mask_v, all_j, mconf, fine

    return Dense().eval()


def coarse_from_dense(mask_v, all_j, mconf):
    import numpy as np
    i = np.nonzero(np.asarray(mask_v)[0])[0]
    return i.tolist(), np.asarray(all_j)[0, i].tolist(), np.asarray(mconf)[0, i].tolist()


def setup_torch(args, dense: bool):
    """Loads the PyTorch model; returns (one run, result of the last run)."""
    silence_warnings()
    import torch
    sys.path.insert(0, PY_DIR)
    from matchgs_train.reference import to_tensor
    t0 = time.perf_counter()
    model = torch_model(args.workdir, args.threads, args.mgw)
    offset = getattr(model, "output_offset", 0.0) if args.mgw else 0.0  # ours reports pixel positions
    x0 = to_tensor(load_png(os.path.join(args.workdir, "image0.png")))
    x1 = to_tensor(load_png(os.path.join(args.workdir, "image1.png")))
    h, w = x0.shape[-2:]
    net = dense_module(model, (h // 8, w // 8), (h // 8, w // 8)) if dense else None
    load_s = time.perf_counter() - t0

    def once():
        with torch.no_grad():
            if dense:
                return net(x0, x1)
            data = {"image0": x0, "image1": x1}
            model(data)
            return data

    def finish(out):
        if dense:
            i, j, c = coarse_from_dense(out[0].numpy(), out[1].numpy(), out[2].numpy())
            res = {"i": i, "j": j, "conf": c}
        else:
            res = {"i": out["i_ids"].tolist(), "j": out["j_ids"].tolist(), "conf": out["mconf"].tolist(),
                   "mkpts0_f": (out["mkpts0_f"] + offset).tolist(), "mkpts1_f": (out["mkpts1_f"] + offset).tolist()}
        res.update({"load_s": load_s, "threads": torch.get_num_threads(), "torch": torch.__version__})
        return res

    return once, finish


def worker_export(args):
    """Exports the ONNX model: the whole graph if the exporter manages, else the dense part."""
    silence_warnings()
    import torch
    import torch.nn as nn
    sys.path.insert(0, PY_DIR)
    from matchgs_train.reference import to_tensor
    model = torch_model(args.workdir, args.threads, args.mgw)
    offset = getattr(model, "output_offset", 0.0) if args.mgw else 0.0  # ours reports pixel positions
    x0 = to_tensor(load_png(os.path.join(args.workdir, "image0.png")))
    x1 = to_tensor(load_png(os.path.join(args.workdir, "image1.png")))
    h, w = x0.shape[-2:]
    info = {"opset": 17, "exporter": "torch.onnx.export(dynamo=False) (TorchScript)", "torch": torch.__version__}

    class Whole(nn.Module):
        def __init__(self):
            super().__init__()
            self.m = model

        def forward(self, image0, image1):
            data = {"image0": image0, "image1": image1}
            self.m(data)
            return data["i_ids"], data["j_ids"], data["mconf"], data["mkpts0_f"], data["mkpts1_f"]

    path = os.path.join(args.workdir, "model.onnx")
    t = time.perf_counter()
    whole_error = None
    try:
        with torch.no_grad():
            torch.onnx.export(Whole().eval(), (x0, x1), path, dynamo=False, opset_version=17,
                              input_names=["image0", "image1"],
                              output_names=["i_ids", "j_ids", "mconf", "mkpts0_f", "mkpts1_f"])
        # An export is only useful if ONNX Runtime can run it.
        import onnxruntime as ort
        sess = ort.InferenceSession(path, providers=["CPUExecutionProvider"])
        sess.run(None, {"image0": x0.numpy(), "image1": x1.numpy()})
        info["part"] = "whole"
    except Exception as e:  # noqa: BLE001 - any failure means: fall back to the dense part
        text = str(e).strip().splitlines()
        whole_error = f"{type(e).__name__}: {text[0] if text else ''}"[:300]
    if whole_error is not None:
        info["whole_graph_error"] = whole_error
        with torch.no_grad():
            torch.onnx.export(dense_module(model, (h // 8, w // 8), (h // 8, w // 8)), (x0, x1), path,
                              dynamo=False, opset_version=17, input_names=["image0", "image1"],
                              output_names=["mask_v", "all_j", "mconf", "fine"])
        info["part"] = "dense"
    info["export_s"] = time.perf_counter() - t
    info["onnx_mb"] = os.path.getsize(path) / 1e6
    write_json(args.out, info)


def setup_ort(args):
    """Loads the ONNX Runtime session (no torch in this process); returns (one run, result)."""
    import numpy as np
    import onnxruntime as ort
    t0 = time.perf_counter()
    so = ort.SessionOptions()
    so.intra_op_num_threads = args.threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    sess = ort.InferenceSession(os.path.join(args.workdir, "model.onnx"), so, providers=["CPUExecutionProvider"])
    x0 = (load_png(os.path.join(args.workdir, "image0.png")).astype(np.float32) / np.float32(255.0))[None, None]
    x1 = (load_png(os.path.join(args.workdir, "image1.png")).astype(np.float32) / np.float32(255.0))[None, None]
    feeds = {"image0": np.ascontiguousarray(x0), "image1": np.ascontiguousarray(x1)}
    names = [o.name for o in sess.get_outputs()]
    load_s = time.perf_counter() - t0

    def once():
        return sess.run(None, feeds)

    def finish(out):
        o = dict(zip(names, out))
        if "i_ids" in o:
            res = {"i": o["i_ids"].tolist(), "j": o["j_ids"].tolist(), "conf": o["mconf"].tolist(), "part": "whole"}
        else:
            i, j, c = coarse_from_dense(o["mask_v"], o["all_j"], o["mconf"])
            res = {"i": i, "j": j, "conf": c, "part": "dense"}
        res.update({"load_s": load_s, "threads": args.threads, "onnxruntime": ort.__version__})
        return res

    return once, finish


def serve(args, setup):
    """A timed engine kept alive across rounds: prints `@@ready`, then for each `run` line on
    stdin runs once and prints `@@t SECONDS`; on `finish` writes the last run's result to --out."""
    once, finish = setup(args)
    print("@@ready", flush=True)
    last = None
    for line in sys.stdin:
        cmd = line.strip()
        if cmd == "run":
            t = time.perf_counter()
            last = once()
            print(f"@@t {time.perf_counter() - t!r}", flush=True)
        elif cmd == "finish":
            res = finish(last if last is not None else once())
            res["peak_rss_self_mb"] = peak_rss_self_mb()
            write_json(args.out, res)
            print("@@done", flush=True)
            return


def worker_baseline(args):
    """Just the imports of the PyTorch worker, for the interpreter + library share of its RSS."""
    silence_warnings()
    import torch  # noqa: F401
    import efficientloftr_inference  # noqa: F401
    write_json(args.out, {"peak_rss_self_mb": peak_rss_self_mb()})


def worker_prepare(args):
    """Seeded weights (training form, safetensors) and the PNG pair."""
    silence_warnings()
    import numpy as np
    import torch
    from PIL import Image
    from safetensors.torch import save_file
    sys.path.insert(0, PY_DIR)
    from matchgs_train.reference import build_model, motorcycle_pair, state_dict_training_form, versions
    torch.set_num_threads(args.threads)
    h, w = parse_size(args.size)
    if not args.mgw:  # with --mgw both engines read that file
        model = build_model("released", args.seed)
        save_file(state_dict_training_form(model), os.path.join(args.workdir, "weights.safetensors"),
                  metadata={"format": "pt"})
    img0, img1, info = motorcycle_pair((h, w))
    for k, im in enumerate((img0, img1)):
        p = os.path.join(args.workdir, f"image{k}.png")
        Image.fromarray(im, mode="L").save(p)
        assert np.array_equal(np.asarray(Image.open(p)), im), "PNG round trip failed"
    v = versions()
    try:
        import onnxruntime
        v["onnxruntime"] = onnxruntime.__version__
    except ImportError:  # only needed without --skip-onnx (the ONNX workers fail clearly then)
        v["onnxruntime"] = None
    write_json(args.out, {"image_info": info, "versions": v, "seed": args.seed})


WORKERS = {
    "prepare": worker_prepare,
    "torch": lambda a: serve(a, lambda b: setup_torch(b, dense=False)),
    "torch-dense": lambda a: serve(a, lambda b: setup_torch(b, dense=True)),
    "export": worker_export,
    "ort": lambda a: serve(a, setup_ort),
    "baseline": worker_baseline,
}

# ------------------------------------------------------------------------------------------------
# Parent: orchestration, measurement, report
# ------------------------------------------------------------------------------------------------


def run_measured(cmd, log_path, env=None, timeout=None):
    """Runs ``cmd`` as a child process (stdout+stderr to ``log_path``) and returns
    (exit code, wall seconds, that child's peak RSS in MB from wait4)."""
    t = time.perf_counter()
    with open(log_path, "ab") as log:
        log.write(("$ " + " ".join(shlex.quote(c) for c in cmd) + "\n").encode())
        log.flush()
        p = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            pid, status, ru = os.wait4(p.pid, os.WNOHANG)
            if pid == p.pid:
                break
            if deadline is not None and time.monotonic() > deadline:
                p.kill()
                pid, status, ru = os.wait4(p.pid, 0)
                break
            time.sleep(0.05)
    p.returncode = os.waitstatus_to_exitcode(status)
    return p.returncode, time.perf_counter() - t, ru.ru_maxrss / 1024.0


def tail(path, n=25):
    try:
        with open(path, errors="replace") as fh:
            return "".join(fh.readlines()[-n:])
    except OSError:
        return ""


class Failure(Exception):
    pass


def worker_cmd(args, name, out, repeats=None):
    """The command line of worker ``name``: this script, or ``args.script`` (compare_loftr.py runs
    its own workers through this machinery)."""
    script = getattr(args, "script", None) or os.path.abspath(__file__)
    cmd = [sys.executable, script, "--worker", name, "--workdir", args.workdir, "--out", out,
           "--size", args.size_str, "--threads", str(args.threads), "--repeats", str(repeats or args.repeats),
           "--warmup", str(args.warmup), "--seed", str(args.seed)]
    if getattr(args, "mgw", None):
        cmd += ["--mgw", args.mgw]
    return cmd


def run_worker(args, name, log, timeout=3600):
    out = os.path.join(args.workdir, f"{name}.json")
    if os.path.exists(out):
        os.remove(out)
    print(f"[compare] {name} ...", flush=True)
    rc, wall, rss = run_measured(worker_cmd(args, name, out), log, timeout=timeout)
    if rc != 0 or not os.path.exists(out):
        raise Failure(f"worker {name} failed (exit {rc}); log {log}:\n{tail(log)}")
    res = read_json(out)
    res["peak_rss_mb"] = rss
    res["wall_s"] = wall
    return res


class Served:
    """An engine worker kept alive across the interleaved rounds (see `serve`). ``name`` names the
    engine (and its output file); ``worker`` the worker it runs (default: ``name``)."""

    def __init__(self, args, name, log, worker=None):
        self.name, self.log = name, log
        self.out = os.path.join(args.workdir, f"{name}.json")
        if os.path.exists(self.out):
            os.remove(self.out)
        cmd = worker_cmd(args, worker or name, self.out)
        self.logf = open(log, "ab")
        self.logf.write(("$ " + " ".join(shlex.quote(c) for c in cmd) + "\n").encode())
        self.logf.flush()
        self.p = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self.logf,
                                  text=True, bufsize=1)
        self.times = []

    def _expect(self, prefix):
        while True:
            line = self.p.stdout.readline()
            if not line:
                self.p.kill()
                raise Failure(f"worker {self.name} died; log {self.log}:\n{tail(self.log)}")
            if line.startswith(prefix):
                return line[len(prefix):].strip()

    def ready(self):
        self._expect("@@ready")

    def run(self, timed=True):
        self.p.stdin.write("run\n")
        self.p.stdin.flush()
        t = float(self._expect("@@t "))
        if timed:
            self.times.append(t)
        return t

    def finish(self):
        self.p.stdin.write("finish\n")
        self.p.stdin.flush()
        self._expect("@@done")
        self.p.stdin.close()
        _, status, ru = os.wait4(self.p.pid, 0)
        self.p.returncode = os.waitstatus_to_exitcode(status)
        self.logf.close()
        res = read_json(self.out)
        res["times_s"] = self.times
        res["peak_rss_mb"] = ru.ru_maxrss / 1024.0
        return res


def build_ours(args, log):
    if args.matchgs:
        return args.matchgs, "given with --matchgs"
    cmd = ["cargo", "build", "--release", "-p", "matchgs", "--bin", "matchgs"]
    print("[compare] " + " ".join(cmd), flush=True)
    rc, _, _ = run_measured(cmd, log)
    if rc != 0:
        raise Failure(f"cargo build failed; log {log}:\n{tail(log)}\n(use --matchgs PATH to run an existing binary)")
    return os.path.join(REPO, "target", "release", "matchgs"), "cargo build --release -p matchgs"


class Ours:
    """matchgs convert once, then one `matchgs match --json` process per run. ``tag`` tells the JSON
    outputs of several instances of one precision apart (e.g. one per thread count);
    ``convert_extra``: more `matchgs convert` arguments (e.g. ``--strict``)."""

    converted = set()  # convert command lines already run by this process

    def __init__(self, args, log, binary, dtype="f32", tag=None, convert_extra=(), fine="sparse"):
        self.args, self.log, self.binary, self.dtype = args, log, binary, dtype
        self.fine = fine
        self.tag = tag or (dtype if fine == "sparse" else f"{dtype}-{fine}")
        weights = os.path.join(args.workdir, "weights.safetensors")
        self.mgw = os.path.join(args.workdir, "model.mgw" if dtype == "f32" else f"model_{dtype}.mgw")
        given = {"f32": getattr(args, "mgw", None), "int8": getattr(args, "mgw_int8", None)}
        if getattr(args, "mgw", None):  # a trained model's files, run as they are
            if not given.get(dtype):
                raise Failure(f"--mgw runs ours in f32 (and int8 with --mgw-int8), not {dtype}")
            self.mgw = given[dtype]
        conv = [binary, "convert", weights, self.mgw, "--dtype", dtype, *convert_extra]
        if getattr(args, "mgw", None):
            pass
        elif tuple(conv) not in Ours.converted:  # several instances of one precision convert once
            print("[compare] " + " ".join(conv[:4]) + " ... convert", flush=True)
            rc, _, _ = run_measured(conv, log)
            if rc != 0:
                raise Failure(f"matchgs convert failed; log {log}:\n{tail(log)}")
            Ours.converted.add(tuple(conv))
        help_text = subprocess.run([binary, "match", "--help"], capture_output=True, text=True).stdout
        self.has_threads = "--threads" in help_text
        self.warmup = args.ours_warmup if "--warmup" in help_text else 0
        self.base = [binary, "match", os.path.join(args.workdir, "image0.png"),
                     os.path.join(args.workdir, "image1.png"), "--weights", self.mgw, "--resize", "none",
                     "--mode", "full"]
        if "--refine" in help_text:  # the network's work only, as PyTorch and ONNX Runtime do it
            self.base += ["--refine", "none"]
        if "--fine" in help_text:  # sparse (the default) or dense fine FPN: the same matches
            self.base += ["--fine", fine]
        if self.has_threads:
            self.base += ["--threads", str(args.threads)]
        if self.warmup:
            self.base += ["--warmup", str(self.warmup)]
        self.runs = []
        self.k = 0

    def run(self, timed=True):
        js = os.path.join(self.args.workdir, f"ours_{self.tag}_{self.k}.json")
        self.k += 1
        rc, wall, rss = run_measured(self.base + ["--json", js], self.log)
        if rc != 0 or not os.path.exists(js):
            raise Failure(f"matchgs match failed (exit {rc}); log {self.log}:\n{tail(self.log)}")
        doc = read_json(js)
        if timed:
            self.runs.append({"timings_ms": doc["timings_ms"], "rss": rss, "wall": wall, "doc": doc})
        return doc["timings_ms"]["match"] / 1e3

    def finish(self):
        runs = self.runs
        last = runs[-1]["doc"]
        dense_keys = ("backbone", "transformer", "head", "coarse_matching", "fine_fpn")
        return {
            "times_s": [r["timings_ms"]["match"] / 1e3 for r in runs],
            "dense_s": [sum(r["timings_ms"].get(k, 0.0) for k in dense_keys) / 1e3 for r in runs],
            "phases_ms": {k: statistics.median(r["timings_ms"][k] for r in runs) for k in runs[0]["timings_ms"]},
            "peak_rss_mb": max(r["rss"] for r in runs),
            "threads": self.args.threads if self.has_threads else 1,
            "warmup": self.warmup,
            "threads_note": "" if self.has_threads else "no --threads in matchgs match yet: single-threaded",
            "dtype": self.dtype if self.fine == "sparse" else f"{self.dtype}, {self.fine} fine FPN",
            "fpn_work": last.get("fine_fpn_work"),
            "i": [m["i"] for m in last["matches"]],
            "j": [m["j"] for m in last["matches"]],
            "xy": [[m["x0"], m["y0"], m["x1"], m["y1"]] for m in last["matches"]],
            "workspace_mb": last.get("workspace_bytes", 0) / 1e6,
            "mgw_mb": os.path.getsize(self.mgw) / 1e6,
            "kernels": os.environ.get("MATCHGS_KERNELS", "default (best detected)"),
            "command": " ".join(shlex.quote(c) for c in self.base + ["--json", "OUT.json"]),
        }


def compare_sets(ref, other):
    a = set(zip(ref["i"], ref["j"]))
    b = set(zip(other["i"], other["j"]))
    union = a | b
    return {"n_ref": len(a), "n_other": len(b), "common": len(a & b),
            "jaccard": (len(a & b) / len(union)) if union else 1.0}


def fine_diff(torch_res, ours):
    """Median and max |difference| of the fine coordinates on the common (i, j) matches."""
    ref = {}
    for i, j, p0, p1 in zip(torch_res["i"], torch_res["j"], torch_res["mkpts0_f"], torch_res["mkpts1_f"]):
        ref[(i, j)] = (p0[0], p0[1], p1[0], p1[1])
    d = []
    for i, j, xy in zip(ours["i"], ours["j"], ours["xy"]):
        r = ref.get((i, j))
        if r is not None:
            d.append(max(abs(a - b) for a, b in zip(xy, r)))
    if not d:
        return None
    return {"median_px": statistics.median(d), "max_px": max(d), "n": len(d)}


def machine():
    model, mhz, flags = "unknown", None, []
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name") and model == "unknown":
                    model = line.split(":", 1)[1].strip()
                if line.startswith("cpu MHz") and mhz is None:
                    mhz = float(line.split(":", 1)[1])
                if line.startswith("flags"):
                    flags = line.split(":", 1)[1].split()
    except OSError:
        pass
    isa = [f for f in ("avx2", "fma", "avx512f", "avx512_vnni", "avx_vnni", "amx_tile") if f in flags]
    mem = None
    try:
        with open("/proc/meminfo") as fh:
            mem = int(fh.readline().split()[1]) / 1024 / 1024
    except (OSError, ValueError, IndexError):
        pass
    return {"cpu": model, "mhz": mhz, "cores": os.cpu_count(), "isa": isa, "mem_gb": mem,
            "kernel": platform.release(), "python": platform.python_version()}


def git_state():
    """Commit and whether the tree that ours is built from has uncommitted changes."""
    try:
        head = subprocess.run(["git", "-C", REPO, "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", REPO, "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, check=True).stdout.strip()
        return f"commit {head}" + (" plus uncommitted changes in the working tree" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return None


def loadavg():
    try:
        return os.getloadavg()
    except OSError:
        return None


def med(v):
    return statistics.median(v) if v else float("nan")


def fmt_ms(s):
    return f"{s * 1e3:.0f}"


def report_head(title, R, started, finished, script="benches/compare/compare.py"):
    """Title, date, the exact command (``script`` and this process's arguments), machine and load
    average: the first lines of a report."""
    m = R["machine"]
    cmd = f"~/.venvs/ref/bin/python {script} " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    lines = [title, ""]
    lines.append(f"- Date: {started} (finished {finished})")
    lines.append(f"- Command: `{cmd.strip()}`")
    lines.append(f"- Machine: {m['cpu']}, {m['cores']} cores, {m['mhz']:.0f} MHz, ISA {'/'.join(m['isa'])}, "
                 f"{m['mem_gb']:.0f} GB RAM, Linux {m['kernel']}" if m["mhz"] else f"- Machine: {m['cpu']}, {m['cores']} cores")
    la0, la1 = R["load_before"], R["load_after"]
    if la0 and la1:
        lines.append(f"- Load average (1/5/15 min) before: {la0[0]:.2f}/{la0[1]:.2f}/{la0[2]:.2f}, after: "
                     f"{la1[0]:.2f}/{la1[1]:.2f}/{la1[2]:.2f} (a shared machine: other jobs slow every engine)")
    return lines


def ratio_text(ref_s, t):
    """``ref_s / t`` as "N.NNx faster", or "N.NNx slower" when ``t`` is the longer."""
    return f"{ref_s / t:.2f}x faster" if t <= ref_s else f"{t / ref_s:.2f}x slower"


def report(args, R, started, finished):
    m = R["machine"]
    lines = report_head("# MatchGS-rs vs PyTorch vs ONNX Runtime", R, started, finished)
    v = R["prepare"]["versions"]
    lines.append(f"- Software: torch {v.get('torch')}, efficientloftr-inference {v.get('efficientloftr_inference')}, "
                 f"onnxruntime {v.get('onnxruntime')}, numpy {v.get('numpy')}, Python {m['python']}")
    g = R.get("git")
    if g:
        lines.append(f"- Ours from: {g}")
    h, w = parse_size(args.size_str)
    model_text = (f"the trained model `{args.mgw}` (PyTorch: rebuilt from the file by `matchgs_train.arch`; "
                  f"ours: the file" + (f", and `{args.mgw_int8}` for int8" if args.mgw_int8 else "") + ")"
                  if args.mgw else
                  f"released architecture, seeded random weights (seed {args.seed}, BN calibrated, conditioned)")
    lines.append(f"- Input: {w}x{h} (WxH), scikit-image Motorcycle stereo pair (grayscale, centre crop, resize); "
                 f"{model_text}, full mode, the file's threshold, border 2")
    ours_w = R["ours-f32"].get("warmup", 0) if R.get("ours-f32") else 0
    lines.append(f"- Runs: {args.warmup} warm-up + {args.repeats} timed rounds, every engine once per round in a "
                 f"rotating order (PyTorch and ONNX Runtime in long-lived processes; ours "
                 f"{len(R['ours-f32']['times_s']) if R.get('ours-f32') else 0} timed `matchgs match` process(es) per precision, one pair "
                 f"each, " + (f"timed after {ours_w} untimed warm-up match(es) in the same process (`--warmup {ours_w}`)"
                              if ours_w else "each a cold process (first-touch page faults of the workspace included)")
                 + "); medians")
    lines.append("")
    lines.append("| engine | work | threads | median ms | min ms | vs PyTorch (same work) | peak RSS MB |")
    lines.append("|---|---|---:|---:|---:|---:|---:|")
    tf = R.get("torch")
    td = R.get("torch-dense")
    rows = []
    if tf:
        rows.append(("PyTorch", "whole pipeline", tf["threads"], tf["times_s"], med(tf["times_s"]), tf["peak_rss_mb"]))
    if td:
        rows.append(("PyTorch", "dense part", td["threads"], td["times_s"], med(td["times_s"]), td["peak_rss_mb"]))
    o = R.get("ort")
    if o:
        rows.append(("ONNX Runtime", "dense part" if o["part"] == "dense" else "whole pipeline", o["threads"],
                     o["times_s"], med(o["times_s"]), o["peak_rss_mb"]))
    ours_keys = [k for k in R if k.startswith("ours-") and isinstance(R[k], dict) and "times_s" in R[k]]
    for key in ours_keys:
        u = R[key]
        name = f"MatchGS-rs (ours, {u['dtype']})"
        rows.append((name, "whole pipeline", u["threads"], u["times_s"], med(u["times_s"]), u["peak_rss_mb"]))
        rows.append((name, "dense part (phases)", u["threads"], u["dense_s"], med(u["dense_s"]), u["peak_rss_mb"]))
    for name, work, thr, times, t, rss in rows:
        ref = tf if work == "whole pipeline" else td
        if ref and not (name == "PyTorch"):
            ratio = ratio_text(med(ref["times_s"]), t)
        elif name == "PyTorch":
            ratio = "1 (reference)"
        else:
            ratio = "n/a"
        lines.append(f"| {name} | {work} | {thr} | {fmt_ms(t)} | {fmt_ms(min(times))} | {ratio} | {rss:.0f} |")
    lines.append("")
    b = R.get("baseline")
    if b:
        lines.append(f"- `python -c 'import torch, efficientloftr_inference'` alone peaks at {b['peak_rss_mb']:.0f} MB "
                     f"(the interpreter and library share of the PyTorch rows).")
    e = R.get("export")
    if e:
        if e["part"] == "dense":
            lines.append(f"- ONNX: the whole graph does not export ({e.get('whole_graph_error')}); exported the dense "
                         f"part: backbone + coarse transformer + coarse matching up to the per-row mutual-nearest "
                         f"decision (all L0 x L1 work) + fine FPN with the final full-resolution upsample; not in "
                         f"the graph: the row selection (numpy), window unfold and fine matching. "
                         f"{e['onnx_mb']:.0f} MB, opset {e['opset']}, {e['exporter']}.")
        else:
            lines.append(f"- ONNX: whole graph exported ({e['onnx_mb']:.0f} MB, opset {e['opset']}).")
    for key in ours_keys:
        u = R[key]
        ph = u["phases_ms"]
        order = [k for k in ("backbone", "transformer", "head", "coarse_matching", "fine_fpn", "fine_matching") if k in ph]
        lines.append(f"- Ours ({u['dtype']}) per phase (median ms): " + ", ".join(f"{k} {ph[k]:.0f}" for k in order)
                     + (f"; fine FPN work {', '.join(f'{100 * v:.0f} %' for v in u['fpn_work'])} of dense"
                        if u.get("fpn_work") and None not in u["fpn_work"] else "")
                     + f"; workspace {u['workspace_mb']:.0f} MB, weights file {u['mgw_mb']:.0f} MB; kernels: "
                     f"{u['kernels']}" + (f"; {u['threads_note']}" if u["threads_note"] else ""))
        lines.append(f"- Ours: `{u['command']}` (time = JSON `timings_ms.match`; dense part = backbone + transformer "
                     f"+ coarse_matching + fine_fpn phases; ours never materialises the full-resolution fine map "
                     f"nor the L0 x L1 matrix).")
    lines.append("")
    lines.append("Same work (coarse matches as (i, j) sets):")
    lines.append("")
    pairs = [(f"{k}_vs_torch", f"ours ({R[k]['dtype']}) vs PyTorch") for k in ours_keys]
    for key, label in pairs + [("ort_vs_torch", "ONNX Runtime vs PyTorch"),
                       ("dense_vs_torch", "PyTorch dense module vs PyTorch pipeline")]:
        c = R.get(key)
        if c:
            lines.append(f"- {label}: {c['n_other']} vs {c['n_ref']} matches, {c['common']} in common, "
                         f"Jaccard {c['jaccard']:.4f}")
    fd = R.get("fine_diff")
    if fd:
        lines.append(f"- fine coordinates, ours (f32) vs PyTorch on the {fd['n']} common matches: median "
                     f"{fd['median_px']:.2e} px, max {fd['max_px']:.2e} px")
    for note in R.get("notes", []):
        lines.append(f"- {note}")
    return "\n".join(lines) + "\n"


def interleave(args, engines, skip_ours=False):
    """``args.warmup`` untimed, then timed rounds: every engine of ``engines`` ((name, engine)
    pairs; names starting with "ours" take ``args.ours_repeats`` timed runs, the others
    ``args.repeats``) once per round, in an order that rotates each round."""
    ours_n = args.ours_repeats if args.ours_repeats is not None else args.repeats
    rounds = args.warmup + max(args.repeats, ours_n if not skip_ours else 0)
    for r in range(rounds):
        timed = r >= args.warmup
        k = r % max(1, len(engines))
        order = engines[k:] + engines[:k]
        done = []
        for name, e in order:
            n_timed = r - args.warmup + 1
            limit = ours_n if name.startswith("ours") else args.repeats
            if timed and n_timed > limit:
                continue
            t = e.run(timed=timed)
            done.append(f"{name} {t * 1e3:.0f} ms")
            time.sleep(0.2)  # let thread pools that spin after a run go idle
        tag = "warm-up" if not timed else f"round {r - args.warmup + 1}"
        print(f"[compare] {tag}: " + ", ".join(done), flush=True)


def parent(args):
    started = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    if args.prepare_only and args.workdir is None:
        print("[compare] --prepare-only needs --workdir DIR", file=sys.stderr)
        return 2
    own_dir = args.workdir is None
    if own_dir:
        args.workdir = tempfile.mkdtemp(prefix="matchgs_compare_")
    os.makedirs(args.workdir, exist_ok=True)
    log = os.path.join(args.workdir, "log.txt")
    print(f"[compare] work directory {args.workdir} (log: {log})", flush=True)
    R = {"machine": machine(), "load_before": loadavg(), "notes": [], "git": git_state()}
    engines = []
    try:
        R["prepare"] = run_worker(args, "prepare", log)
        if args.prepare_only:
            print(f"[compare] wrote {args.workdir}/weights.safetensors, image0.png, image1.png")
            return 0
        if not args.skip_ours:
            binary, how = build_ours(args, log)
            R["notes"].append(f"ours built with: {how}")
        if not args.skip_torch:
            R["baseline"] = run_worker(args, "baseline", log)
        if not args.skip_onnx:
            R["export"] = run_worker(args, "export", log)
        # Interleaved rounds: every engine once per round, in a rotating order, so that a change
        # of load on a shared machine hits all engines alike.
        if not args.skip_torch:
            engines.append(("torch", Served(args, "torch", log)))
            if not args.mgw:  # the dense module is the released architecture's (no patch head)
                engines.append(("torch-dense", Served(args, "torch-dense", log)))
        if not args.skip_onnx:
            engines.append(("ort", Served(args, "ort", log)))
        for name, e in engines:
            print(f"[compare] loading {name} ...", flush=True)
            e.ready()
        if not args.skip_ours:
            for dt in args.ours_dtypes.split(","):
                for fine in args.ours_fine.split(","):
                    e = Ours(args, log, binary, dt, fine=fine)
                    engines.append((f"ours-{e.tag}", e))
        interleave(args, engines, skip_ours=args.skip_ours)
        for name, e in engines:
            R[name] = e.finish()
    except Failure as e:
        print(f"[compare] FAILED: {e}", file=sys.stderr)
        return 1
    finally:
        for _, e in engines:
            p = getattr(e, "p", None)
            if p is not None and p.poll() is None and p.returncode is None:
                p.kill()
    R["load_after"] = loadavg()
    for k in [k for k in R if k.startswith("ours-")]:
        if R.get("torch"):
            R[f"{k}_vs_torch"] = compare_sets(R["torch"], R[k])
    if R.get("torch") and R.get("ours-f32"):
        R["fine_diff"] = fine_diff(R["torch"], R["ours-f32"])
    if R.get("torch") and R.get("ort"):
        R["ort_vs_torch"] = compare_sets(R["torch"], R["ort"])
    if R.get("torch") and R.get("torch-dense"):
        R["dense_vs_torch"] = compare_sets(R["torch"], R["torch-dense"])
    finished = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    return finish_run(args, R, report(args, R, started, finished), own_dir, "compare")


def finish_run(args, R, text, own_dir, tag):
    """Prints the report, writes it to ``--results`` and ``results.json`` to the work folder, and
    removes the work folder unless it was given or ``--keep``; returns the exit status."""
    print()
    print(text)
    if args.results:
        with open(args.results, "w") as fh:
            fh.write(text)
        print(f"[{tag}] wrote {args.results}")
    with open(os.path.join(args.workdir, "results.json"), "w") as fh:
        json.dump(R, fh, indent=1, default=str)
    if own_dir and not args.keep:
        shutil.rmtree(args.workdir, ignore_errors=True)
    else:
        print(f"[{tag}] kept {args.workdir}")
    return 0


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", default="640x480", help="WxH, sides multiples of 32 (default 640x480)")
    ap.add_argument("--threads", type=int, default=2, help="threads for every engine (default 2)")
    ap.add_argument("--repeats", type=int, default=5, help="timed runs per engine (default 5)")
    ap.add_argument("--ours-repeats", type=int, default=None,
                    help="timed runs (processes) of ours (default: --repeats)")
    ap.add_argument("--warmup", type=int, default=1, help="untimed runs before PyTorch/ORT timing (default 1)")
    ap.add_argument("--ours-warmup", type=int, default=1,
                    help="untimed matches each `matchgs match` process runs before its timed one, on the same "
                         "workspace (default 1, like the other engines' warm-up; 0: a cold process)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the random weights (default 0)")
    ap.add_argument("--workdir", default=None, help="keep intermediate files here (default: a temp dir, removed)")
    ap.add_argument("--keep", action="store_true", help="keep the temp work directory")
    ap.add_argument("--results", default=os.path.join(HERE, "RESULTS.md"),
                    help="Markdown output (default benches/compare/RESULTS.md; '' to skip)")
    ap.add_argument("--matchgs", default=None, help="use this matchgs binary instead of cargo build/run")
    ap.add_argument("--prepare-only", action="store_true",
                    help="only write weights.safetensors and the PNG pair to --workdir (inputs for the Rust benches)")
    ap.add_argument("--mgw", default=None, metavar="FILE",
                    help="a trained EfficientLoFTR .mgw (f32) instead of the seeded released architecture: "
                         "PyTorch runs it rebuilt from the file, ours runs the file (needs --skip-onnx; no "
                         "dense-part rows)")
    ap.add_argument("--mgw-int8", default=None, metavar="FILE", help="with --mgw: ours' int8 file of that model")
    ap.add_argument("--skip-torch", action="store_true")
    ap.add_argument("--skip-onnx", action="store_true")
    ap.add_argument("--skip-ours", action="store_true")
    ap.add_argument("--ours-fine", default="sparse",
                    help="fine FPN passes of ours, comma-separated: sparse, dense (default sparse)")
    ap.add_argument("--ours-dtypes", default="f32,f16,int8",
                    help="weight precisions of ours, each converted from the same weights (default f32,f16,int8)")
    ap.add_argument("--worker", choices=sorted(WORKERS), help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    args = ap.parse_args()
    args.size_str = args.size
    try:
        parse_size(args.size)  # validate early
    except argparse.ArgumentTypeError as e:
        ap.error(str(e))
    if args.threads < 1 or args.repeats < 1:
        ap.error("--threads and --repeats must be at least 1")
    if args.mgw_int8 and not args.mgw:
        ap.error("--mgw-int8 goes with --mgw")
    if args.mgw and not args.skip_onnx and not args.worker:
        ap.error("--mgw needs --skip-onnx (the ONNX export is the released architecture's)")
    for name in ("mgw", "mgw_int8"):
        path = getattr(args, name)
        if path:
            if not os.path.isfile(path):
                ap.error(f"--{name.replace('_', '-')} {path}: no such file")
            setattr(args, name, os.path.abspath(path))
    if args.worker:
        WORKERS[args.worker](args)
        return 0
    os.chdir(REPO)
    return parent(args)


if __name__ == "__main__":
    sys.exit(main())
