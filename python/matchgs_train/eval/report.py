"""Several protocols on the same matchers in one run, as one JSON-able report, and its markdown
tables."""
from __future__ import annotations

import datetime
import math
import os
import platform
import sys
from typing import Sequence, Tuple, Union

import cv2
import numpy as np

from .common import RANSAC_ORDERS, unique_names
from .homography import eval_homography
from .pose import eval_dataset, eval_strecha
from .stereo import eval_motorcycle

SetSpec = Union[str, Tuple[str, dict]]


def machine_info() -> dict:
    proc = platform.processor() or ""
    if not proc or proc == platform.machine():
        try:
            with open("/proc/cpuinfo") as f:
                for line in f:
                    if line.lower().startswith("model name"):
                        proc = line.split(":", 1)[1].strip()
                        break
        except OSError:
            pass
    info = {"processor": proc or platform.machine(), "machine": platform.machine(), "cpu_count": os.cpu_count(),
            "platform": platform.platform(), "python": platform.python_version(),
            "opencv": cv2.__version__, "opencv_threads": cv2.getNumThreads(), "numpy": np.__version__}
    if "torch" in sys.modules:
        torch = sys.modules["torch"]
        info["torch"] = torch.__version__
        info["torch_threads"] = torch.get_num_threads()
    return info


def evaluate_all(matchers, sets: Sequence[SetSpec] = ("motorcycle", "homography"), verbose: bool = True) -> dict:
    """Runs each set on all matchers. ``sets`` items: ``"motorcycle"``, ``"homography"``,
    ``"dataset:DIR"``, ``"strecha:DIR"``, or ``(name, kwargs)`` with the keyword arguments of the protocol function
    (e.g. ``("homography", {"pairs_per_photo": 3})``, ``("dataset:/data/ds", {"max_pairs": 50})``).
    Returns ``{"meta": {...}, "methods": [names], "sets": {key: result}}`` (plain Python types,
    floats may be inf/nan: see :func:`json_safe`)."""
    matchers = list(matchers)
    out = {"meta": {"date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                    "machine": machine_info()},
           "methods": unique_names(matchers), "sets": {}}
    for spec in sets:
        name, kw = (spec, {}) if isinstance(spec, str) else (spec[0], dict(spec[1]))
        if name == "motorcycle":
            res = eval_motorcycle(matchers, verbose=verbose, **kw)
        elif name == "homography":
            res = eval_homography(matchers, verbose=verbose, **kw)
        elif name.startswith("dataset:"):
            res = eval_dataset(matchers, name.split(":", 1)[1], verbose=verbose, **kw)
        elif name.startswith("strecha:"):
            res = eval_strecha(matchers, name.split(":", 1)[1], verbose=verbose, **kw)
        else:
            raise ValueError(f"unknown set {name!r} (motorcycle, homography, dataset:DIR, strecha:DIR)")
        key = name
        while key in out["sets"]:
            key += "'"
        out["sets"][key] = res
    return out


def json_safe(obj):
    """numpy -> Python; non-finite floats -> None (inf = failure, nan = undefined, see EVAL.md)."""
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist())
    if isinstance(obj, (np.bool_, bool)):
        return bool(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        v = float(obj)
        return v if math.isfinite(v) else None
    return obj


def _fmt(v, kind: str) -> str:
    if v is None:
        return "-"
    if isinstance(v, float) and math.isnan(v):
        return "-"
    if isinstance(v, float) and math.isinf(v):
        return "inf"
    if kind == "int":
        return f"{int(round(v))}"
    if kind == "f1":
        return f"{v:.1f}"
    if kind == "f2":
        return f"{v:.2f}"
    if kind == "f3":
        return f"{v:.3f}"
    if kind == "pct":
        return f"{100 * v:.1f}"
    return str(v)


_COLUMNS = {
    "motorcycle": [("matches", "matches", "int"), ("valid GT", "valid", "int"), ("PCK@1", "pck@1", "f3"),
                   ("PCK@3", "pck@3", "f3"), ("PCK@5", "pck@5", "f3"), ("correct@3", "correct@3", "int"),
                   ("median EPE px", "median_epe", "f2"), ("R err deg", "R_err", "f2"), ("t err deg", "t_err", "f2"),
                   ("pose err deg", "err", "f2"), ("pose inliers", "inliers", "int"), ("ms", "wall_ms", "f1"),
                   ("reported ms", "reported_ms", "f1"), ("fine FPN work", "fine_fpn_work", "f2")],
    "homography": [("pairs", "pairs", "int"), ("matches/pair", "matches", "f1"), ("prec@1", "prec@1", "f3"),
                   ("prec@3", "prec@3", "f3"), ("prec@5", "prec@5", "f3"), ("AUC@3", "auc@3", "pct"),
                   ("AUC@5", "auc@5", "pct"), ("AUC@10", "auc@10", "pct"), ("median corner err px", "median_corner_err", "f2"),
                   (f"median, {RANSAC_ORDERS} RANSAC input orders", "median_corner_err_orders_range", "str"),
                   ("LS on GT inliers px", "median_oracle_corner_err", "f2"), ("failures", "failures", "int"), ("ms/pair", "wall_ms", "f1"), ("reported ms", "reported_ms", "f1"), ("fine FPN work", "fine_fpn_work", "f2")],
    "dataset": [("pairs", "pairs", "int"), ("AUC@5", "auc@5", "pct"), ("AUC@10", "auc@10", "pct"),
                ("AUC@20", "auc@20", "pct"),
                (f"AUC@5/10/20, mean of {RANSAC_ORDERS} RANSAC input orders", "auc_orders_summary", "str"),
                ("matches/pair", "matches", "f1"), ("epi prec", "epi_prec", "f3"),
                ("epi <0.5 px", "epi@0.5px", "f3"), ("epi <1 px", "epi@1.0px", "f3"),
                ("median epi px", "median_epi_px", "f2"),
                ("median err deg", "median_err", "f2"), ("failures", "failures", "int"), ("ms/pair", "wall_ms", "f1"),
                ("reported ms", "reported_ms", "f1"), ("fine FPN work", "fine_fpn_work", "f2")],
}


def to_markdown(report: dict) -> str:
    """One table per set (one row per method), the machine and the date. AUCs are in percent."""
    meta = report.get("meta", {})
    mach = meta.get("machine", {})
    lines = ["# MatchGS evaluation", "",
             f"- date: {meta.get('date', '?')}",
             f"- machine: {mach.get('processor', '?')}, {mach.get('cpu_count', '?')} CPUs ({mach.get('platform', '')})"]
    if "torch_threads" in mach:
        lines.append(f"- torch {mach.get('torch')} with {mach['torch_threads']} threads, OpenCV {mach.get('opencv')}")
    for key, res in report.get("sets", {}).items():
        kind = "dataset" if key.startswith(("dataset", "strecha")) else key.rstrip("'")
        cols = _COLUMNS[kind]
        lines += ["", f"## {key}", ""]
        p = res.get("params", {})
        if kind == "homography":
            lines.append(f"{len(p.get('photos', []))} photos x {p.get('pairs_per_photo')} pairs, seed {p.get('seed')}, "
                         f"{p.get('size')}; RANSAC 3 px on the top {p.get('ransac_max_matches')} matches; AUC in %.")
        elif kind == "motorcycle":
            lines.append(f"Middlebury Motorcycle at {p.get('size')} (scored at {p.get('original_size')}); "
                         "PCK over matches with valid GT; pose: LoFTR RANSAC 0.5 px vs R=I, t=-x.")
        else:
            gaps = f", pairs (i, i+{'/'.join(str(g) for g in p['gaps'])})" if "gaps" in p else ""
            lines.append(f"{p.get('dataset_dir')}{gaps}: {len(p.get('pairs_used', []))} of {p.get('pairs_total')} pairs at "
                         f"{p.get('size')}; LoFTR RANSAC 0.5 px; AUC in %; epi prec: sq. sym. epipolar dist < 5e-4.")
        lines += ["", "| method | " + " | ".join(c[0] for c in cols) + " |",
                  "|---|" + "---|" * len(cols)]
        for name, r in res.get("methods", {}).items():
            lines.append(f"| {name} | " + " | ".join(_fmt(r.get(c[1]), c[2]) for c in cols) + " |")
        if kind == "homography":
            lines += ["", "Per-pair corner errors (px):", ""]
            for name, r in res.get("methods", {}).items():
                ce = ", ".join(_fmt(v, "f2") for v in r.get("corner_errors", []))
                lines.append(f"- {name}: {ce}")
    return "\n".join(lines) + "\n"
