#!/usr/bin/env python3
"""MatchGS-rs LoFTR (f32 and int8) against kornia's LoFTR on PyTorch, in one run: latency and peak RSS.

    ~/.venvs/ref/bin/python benches/compare/compare_loftr.py [--size 640x480] [--threads 1,2] [--repeats 5]

The LoFTR mode of ``compare.py`` (README.md), on that script's machinery (interleaved rounds across
long-lived worker processes, peak RSS per process from ``os.wait4``, same-work checks, Markdown
report with machine, date and command):

* **Weights**: kornia's ``LoFTR(pretrained=None)`` in its default configuration (the released
  outdoor_ds size), seeded random weights made as the LoFTR parity fixtures make them
  (``matchgs_train.tools.make_loftr_fixtures.build("released", seed)``: PyTorch/kornia init under
  ``torch.manual_seed``, BatchNorm/LayerNorm affine randomised, backbone BatchNorm statistics
  calibrated on real photographs), saved once as ``weights.safetensors`` (kornia's key layout,
  ``num_batches_tracked`` dropped, upstream's config in the ``matchgs.config`` metadata as
  ``matchgs_train.tools.export_state_dict`` writes it). Every engine loads that one file.
* **Image pair**: the one of the EfficientLoFTR comparison (scikit-image's Motorcycle stereo pair,
  grayscale, centre crop, resized to ``--size``).
* **kornia**: CPU fp32, ``torch.set_num_threads(N)``, the whole pipeline
  ``model({"image0", "image1"})`` under ``torch.no_grad()``; one long-lived process per thread count.
* **Ours**: ``matchgs convert weights.safetensors model.mgw --dtype D --strict`` (no assumed
  value: the config comes from the metadata) for every ``--ours-dtypes`` precision, then
  ``matchgs match ... --resize none --mode full --threads N --warmup 1 --json`` per run; the time
  is the JSON's ``timings_ms.match``.

Every thread count of ``--threads`` (default ``1,2``) gets its own engines, all interleaved in the
same rounds. Checks: coarse (i, j) sets of ours against kornia's at the same thread count (count,
common, Jaccard) and the fine coordinates on the common matches; kornia's and ours' own results
across thread counts. Written to ``benches/compare/RESULTS_loftr.md`` (``--results``).
"""
from __future__ import annotations

import argparse
import copy
import datetime
import os
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import compare as C  # noqa: E402  (the shared machinery)

# The issue-21 goal, as for EfficientLoFTR: speed-up over kornia at the same thread count.
GOAL_SPEEDUP = {"f32": 2.0, "int8": 4.0}
GOAL_RSS_MB = 300.0

# ------------------------------------------------------------------------------------------------
# Workers
# ------------------------------------------------------------------------------------------------


def worker_prepare(args):
    """Seeded calibrated kornia LoFTR weights (safetensors, with the config metadata) and the PNG pair."""
    C.silence_warnings()
    import numpy as np
    import torch
    import kornia
    from PIL import Image
    from kornia.feature.loftr.loftr import default_cfg
    from safetensors.torch import save_file
    sys.path.insert(0, C.PY_DIR)
    from matchgs_train.tools.export_state_dict import CONFIG_KEY, convert, json_line, merge, select
    from matchgs_train.tools.make_loftr_fixtures import VARIANTS, build, config_of, motorcycle_pair
    torch.set_num_threads(args.threads)
    cfg = config_of(VARIANTS["released"], False)
    # The kornia worker builds LoFTR(pretrained=None), i.e. default_cfg: it must be this model.
    assert cfg == default_cfg, "the 'released' fixture variant is no longer kornia's default config"
    model = build("released", args.seed, temp_bug_fix=False)
    sd, dropped = convert(model.state_dict())
    config = merge(select(cfg), {"matchgs": {"output_offset": 0.0}})
    save_file(sd, os.path.join(args.workdir, "weights.safetensors"),
              metadata={"format": "pt", CONFIG_KEY: json_line(config)})
    h, w = C.parse_size(args.size)
    img0, img1, info = motorcycle_pair((h, w))
    for k, im in enumerate((img0, img1)):
        p = os.path.join(args.workdir, f"image{k}.png")
        Image.fromarray(im, mode="L").save(p)
        assert np.array_equal(np.asarray(Image.open(p)), im), "PNG round trip failed"
    versions = {"torch": torch.__version__, "kornia": kornia.__version__, "numpy": np.__version__}
    C.write_json(args.out, {"image_info": info, "versions": versions, "seed": args.seed, "config": config,
                            "tensors": len(sd), "dropped": dropped})


def setup_kornia(args):
    """kornia's LoFTR strictly loaded from weights.safetensors; returns (one run, result of the last run)."""
    C.silence_warnings()
    import numpy as np
    import torch
    from kornia.feature.loftr import LoFTR
    from safetensors.torch import load_file
    torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    model = LoFTR(pretrained=None)
    missing, unexpected = model.load_state_dict(load_file(os.path.join(args.workdir, "weights.safetensors")),
                                                strict=False)
    bad = [k for k in missing if not k.endswith("num_batches_tracked")]
    if bad or unexpected:
        raise SystemExit(f"weights.safetensors does not fit LoFTR(pretrained=None): missing {bad[:5]}, "
                         f"unexpected {list(unexpected)[:5]}")
    model.eval()
    # kornia returns only the points; the coarse (i, j) ids are in the dict its fine matching gets.
    cap = {}
    model.fine_matching.register_forward_hook(lambda m, i, o: cap.update(data=i[2]))
    x = [torch.from_numpy(C.load_png(os.path.join(args.workdir, f"image{k}.png")).astype(np.float32) / 255.0)[None, None]
         for k in (0, 1)]
    load_s = time.perf_counter() - t0

    def once():
        with torch.no_grad():
            return model({"image0": x[0], "image1": x[1]})

    def finish(out):
        d = cap["data"]
        return {"i": d["i_ids"].tolist(), "j": d["j_ids"].tolist(), "conf": d["mconf"].tolist(),
                "mkpts0_f": out["keypoints0"].tolist(), "mkpts1_f": out["keypoints1"].tolist(),
                "load_s": load_s, "threads": torch.get_num_threads(), "torch": torch.__version__}

    return once, finish


def worker_baseline(args):
    """Just the imports of the kornia worker, for the interpreter + library share of its RSS."""
    C.silence_warnings()
    import torch  # noqa: F401
    from kornia.feature.loftr import LoFTR  # noqa: F401
    C.write_json(args.out, {"peak_rss_self_mb": C.peak_rss_self_mb()})


WORKERS = {
    "prepare": worker_prepare,
    "kornia": lambda a: C.serve(a, setup_kornia),
    "baseline": worker_baseline,
}

# ------------------------------------------------------------------------------------------------
# Parent
# ------------------------------------------------------------------------------------------------


def with_threads(args, n):
    a = copy.copy(args)
    a.threads = n
    return a


def goal_text(dtype, speedup, rss):
    """Whether a row meets the issue-21 goal (speed-up at the same thread count, peak RSS)."""
    want = GOAL_SPEEDUP.get(dtype)
    parts = []
    if want is not None and speedup is not None:
        parts.append(f">= {want:g}x: {'yes' if speedup >= want else 'no'}")
    parts.append(f"RSS < {GOAL_RSS_MB:.0f} MB: {'yes' if rss < GOAL_RSS_MB else 'no'}")
    return ", ".join(parts)


def report(args, R, started, finished):
    lines = C.report_head("# MatchGS-rs LoFTR vs kornia LoFTR (PyTorch)", R, started, finished,
                          script="benches/compare/compare_loftr.py")
    m = R["machine"]
    v = R["prepare"]["versions"]
    lines.append(f"- Software: torch {v.get('torch')}, kornia {v.get('kornia')}, numpy {v.get('numpy')}, "
                 f"Python {m['python']}")
    if R.get("git"):
        lines.append(f"- Ours from: {R['git']}")
    h, w = C.parse_size(args.size_str)
    lines.append(f"- Input: {w}x{h} (WxH), scikit-image Motorcycle stereo pair (grayscale, centre crop, resize), "
                 f"the pair of the EfficientLoFTR comparison")
    lines.append(f"- Model: kornia `LoFTR(pretrained=None)`, default config (outdoor_ds size: ResNet-FPN "
                 f"128/196/256, coarse 4 x self/cross d256 linear attention, fine self/cross d128, window 5, "
                 f"dual softmax thr 0.2, border 2, temp_bug_fix false); seeded random weights (seed {args.seed}, "
                 f"`make_loftr_fixtures.build(\"released\")`: BN/LN affine randomised, BN calibrated); ours "
                 f"converted from the same safetensors with `matchgs convert --strict`")
    ours_any = next((R[k] for k in R if k.startswith("ours-") and isinstance(R[k], dict) and "times_s" in R[k]), None)
    ours_w = ours_any.get("warmup", 0) if ours_any else 0
    n_ours = len(ours_any["times_s"]) if ours_any else 0
    lines.append(f"- Runs: {args.warmup} warm-up + {args.repeats} timed rounds, every engine once per round in a "
                 f"rotating order (kornia in one long-lived process per thread count; ours {n_ours} timed "
                 f"`matchgs match` process(es) per precision and thread count, " +
                 (f"each timed after {ours_w} untimed warm-up match(es) in the same process"
                  if ours_w else "each a cold process") + "); medians; whole pipeline for every engine")
    lines.append(f"- Goal (issue 21): at the same thread count, f32 at least {GOAL_SPEEDUP['f32']:g}x and int8 at "
                 f"least {GOAL_SPEEDUP['int8']:g}x faster than kornia, peak RSS under {GOAL_RSS_MB:.0f} MB")
    lines.append("")
    lines.append("| engine | threads | median ms | min ms | vs kornia (same threads) | goal | peak RSS MB |")
    lines.append("|---|---:|---:|---:|---:|---|---:|")
    for n in args.thread_list:
        k = R.get(f"kornia-t{n}")
        if k:
            lines.append(f"| kornia LoFTR (PyTorch) | {k['threads']} | {C.fmt_ms(C.med(k['times_s']))} | "
                         f"{C.fmt_ms(min(k['times_s']))} | 1 (reference) | | {k['peak_rss_mb']:.0f} |")
        for dt in args.dtypes:
            u = R.get(f"ours-{dt}-t{n}")
            if not u:
                continue
            t = C.med(u["times_s"])
            speedup = C.med(k["times_s"]) / t if k else None
            ratio = C.ratio_text(C.med(k["times_s"]), t) if k else "n/a"
            lines.append(f"| MatchGS-rs (ours, {dt}) | {u['threads']} | {C.fmt_ms(t)} | {C.fmt_ms(min(u['times_s']))} "
                         f"| {ratio} | {goal_text(dt, speedup, u['peak_rss_mb'])} | {u['peak_rss_mb']:.0f} |")
    lines.append("")
    b = R.get("baseline")
    if b:
        lines.append(f"- `python -c 'import torch; from kornia.feature.loftr import LoFTR'` alone peaks at "
                     f"{b['peak_rss_mb']:.0f} MB (the interpreter and library share of the kornia rows).")
    for n in args.thread_list:
        for dt in args.dtypes:
            u = R.get(f"ours-{dt}-t{n}")
            if not u:
                continue
            ph = u["phases_ms"]
            order = ("backbone", "transformer", "coarse_matching", "fine_matching")
            names = [p for p in order if p in ph] + [p for p in ph if p not in order and p not in ("load", "match", "total")]
            lines.append(f"- Ours ({dt}, {n} thread(s)) per phase (median ms): "
                         + ", ".join(f"{p} {ph[p]:.0f}" for p in names)
                         + f"; workspace {u['workspace_mb']:.0f} MB, weights file {u['mgw_mb']:.0f} MB; kernels: "
                         f"{u['kernels']}" + (f"; {u['threads_note']}" if u["threads_note"] else ""))
    if ours_any:
        lines.append(f"- Ours: `{ours_any['command']}` (time = JSON `timings_ms.match`: the `match_pair` call, no "
                     f"weight loading or image decoding)")
    lines.append("")
    lines.append("Same work (coarse matches as (i, j) sets; fine coordinates on the common matches, max over "
                 "x0, y0, x1, y1, in pixels):")
    lines.append("")
    for n in args.thread_list:
        for dt in args.dtypes:
            c = R.get(f"ours-{dt}-t{n}_vs_kornia")
            if not c:
                continue
            fd = R.get(f"ours-{dt}-t{n}_fine")
            fine = (f"; fine coordinates on the {fd['n']} common: median {fd['median_px']:.2e} px, "
                    f"max {fd['max_px']:.2e} px") if fd else ""
            lines.append(f"- ours ({dt}) vs kornia, {n} thread(s): {c['n_other']} vs {c['n_ref']} matches, "
                         f"{c['common']} in common, Jaccard {c['jaccard']:.4f}{fine}")
    for key, label in [("kornia_threads", "kornia"), *[(f"ours-{dt}_threads", f"ours ({dt})") for dt in args.dtypes]]:
        c = R.get(key)
        if c:
            lines.append(f"- {label}, {args.thread_list[0]} vs {args.thread_list[-1]} threads: {c['n_other']} vs "
                         f"{c['n_ref']} matches, Jaccard {c['jaccard']:.4f}")
    for note in R.get("notes", []):
        lines.append(f"- {note}")
    return "\n".join(lines) + "\n"


def parent(args):
    started = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    own_dir = args.workdir is None
    if own_dir:
        args.workdir = tempfile.mkdtemp(prefix="matchgs_compare_loftr_")
    os.makedirs(args.workdir, exist_ok=True)
    log = os.path.join(args.workdir, "log.txt")
    print(f"[compare_loftr] work directory {args.workdir} (log: {log})", flush=True)
    R = {"machine": C.machine(), "load_before": C.loadavg(), "notes": [], "git": C.git_state()}
    engines = []
    try:
        R["prepare"] = C.run_worker(args, "prepare", log)
        if not args.skip_ours:
            binary, how = C.build_ours(args, log)
            R["notes"].append(f"ours built with: {how}")
        if not args.skip_torch:
            R["baseline"] = C.run_worker(args, "baseline", log)
            for n in args.thread_list:
                engines.append((f"kornia-t{n}", C.Served(with_threads(args, n), f"kornia-t{n}", log, worker="kornia")))
            for name, e in engines:
                print(f"[compare_loftr] loading {name} ...", flush=True)
                e.ready()
        if not args.skip_ours:
            for n in args.thread_list:
                for dt in args.dtypes:
                    engines.append((f"ours-{dt}-t{n}", C.Ours(with_threads(args, n), log, binary, dt,
                                                             tag=f"{dt}_t{n}", convert_extra=["--strict"])))
        C.interleave(args, engines, skip_ours=args.skip_ours)
        for name, e in engines:
            R[name] = e.finish()
    except C.Failure as e:
        print(f"[compare_loftr] FAILED: {e}", file=sys.stderr)
        return 1
    finally:
        for _, e in engines:
            p = getattr(e, "p", None)
            if p is not None and p.poll() is None and p.returncode is None:
                p.kill()
    R["load_after"] = C.loadavg()
    first, last = args.thread_list[0], args.thread_list[-1]
    for n in args.thread_list:
        k = R.get(f"kornia-t{n}")
        for dt in args.dtypes:
            u = R.get(f"ours-{dt}-t{n}")
            if k and u:
                R[f"ours-{dt}-t{n}_vs_kornia"] = C.compare_sets(k, u)
                R[f"ours-{dt}-t{n}_fine"] = C.fine_diff(k, u)
    if first != last:
        if R.get(f"kornia-t{first}") and R.get(f"kornia-t{last}"):
            R["kornia_threads"] = C.compare_sets(R[f"kornia-t{first}"], R[f"kornia-t{last}"])
        for dt in args.dtypes:
            if R.get(f"ours-{dt}-t{first}") and R.get(f"ours-{dt}-t{last}"):
                R[f"ours-{dt}_threads"] = C.compare_sets(R[f"ours-{dt}-t{first}"], R[f"ours-{dt}-t{last}"])
    finished = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    return C.finish_run(args, R, report(args, R, started, finished), own_dir, "compare_loftr")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", default="640x480", help="WxH, sides multiples of 32 (default 640x480)")
    ap.add_argument("--threads", default="1,2",
                    help="thread counts, comma-separated; each gets its own engines, all in the same rounds "
                         "(default 1,2)")
    ap.add_argument("--repeats", type=int, default=5, help="timed rounds (default 5)")
    ap.add_argument("--ours-repeats", type=int, default=None, help="timed runs (processes) of ours (default: --repeats)")
    ap.add_argument("--warmup", type=int, default=1, help="untimed rounds first (default 1)")
    ap.add_argument("--ours-warmup", type=int, default=1,
                    help="untimed matches each `matchgs match` process runs before its timed one (default 1; 0: cold)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the random weights (default 0)")
    ap.add_argument("--workdir", default=None, help="keep intermediate files here (default: a temp dir, removed)")
    ap.add_argument("--keep", action="store_true", help="keep the temp work directory")
    ap.add_argument("--results", default=os.path.join(HERE, "RESULTS_loftr.md"),
                    help="Markdown output (default benches/compare/RESULTS_loftr.md; '' to skip)")
    ap.add_argument("--matchgs", default=None, help="use this matchgs binary instead of cargo build")
    ap.add_argument("--skip-torch", action="store_true", help="leave kornia out")
    ap.add_argument("--skip-ours", action="store_true")
    ap.add_argument("--ours-dtypes", default="f32,int8",
                    help="weight precisions of ours, each converted from the same weights (default f32,int8)")
    ap.add_argument("--worker", choices=sorted(WORKERS), help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    args = ap.parse_args()
    args.size_str = args.size
    args.script = os.path.abspath(__file__)
    try:
        C.parse_size(args.size)
        args.thread_list = [int(t) for t in str(args.threads).split(",")]
    except argparse.ArgumentTypeError as e:
        ap.error(str(e))
    except ValueError:
        ap.error(f"--threads {args.threads!r}: expected counts like 1,2")
    args.dtypes = [d for d in args.ours_dtypes.split(",") if d]
    if min(args.thread_list) < 1 or args.repeats < 1:
        ap.error("--threads and --repeats must be at least 1")
    args.threads = args.thread_list[0]  # the workers' (and prepare's) count; engines get their own
    if args.worker:
        WORKERS[args.worker](args)
        return 0
    os.chdir(C.REPO)
    return parent(args)


if __name__ == "__main__":
    sys.exit(main())
