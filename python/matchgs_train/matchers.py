"""Matchers for the evaluation protocols (python/matchgs_train/EVAL.md).

A matcher is any object with

* ``name: str``
* ``match(img0, img1) -> (k0, k1, conf)``: ``img0``/``img1`` uint8 grayscale ``[H, W]``;
  ``k0``/``k1`` float64 ``[N, 2]`` of ``(x, y)`` pixel positions in each input image, in the
  OpenCV convention (the centre of pixel (row i, col j) is at (x, y) = (j, i)); ``conf`` float64
  ``[N]``, higher = better.

Optional: ``last_reported_ms`` (float or None), a time the matcher measured itself for its last
call (the Rust CLI's own "match" time); the protocols record it next to their wall-clock time.

Output frames. Upstream EfficientLoFTR's raw fine keypoints are in a "pixel index - 3.5" frame
(the fine-window arithmetic). Checkpoints trained by upstream's own code are supervised in that
frame as if it were the pixel frame (offset 0); models trained by ``matchgs_train`` are
supervised so that raw + 3.5 is the pixel (``arch.OUTPUT_OFFSET``). :class:`TorchMatcher` adds
the model's own ``output_offset`` attribute (0 when absent); the Rust matcher applies the offset
its ``.mgw`` records (``output.offset``), so :class:`MgwMatcher` takes its coordinates as they
are.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import tempfile
import time
import warnings
from typing import Optional, Tuple

import cv2
import numpy as np

from . import REPO_ROOT as _REPO_ROOT

Matches = Tuple[np.ndarray, np.ndarray, np.ndarray]

__all__ = ["SiftMatcher", "TorchMatcher", "MgwMatcher", "empty_matches", "check_gray", "timed_match"]



def empty_matches() -> Matches:
    return np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0)


def check_gray(img: np.ndarray, multiple: int = 1, what: str = "image") -> np.ndarray:
    """Validate a uint8 [H, W] image (sides multiples of ``multiple``); returns it contiguous."""
    img = np.asarray(img)
    if img.dtype != np.uint8 or img.ndim != 2:
        raise ValueError(f"{what}: expected uint8 [H, W] grayscale, got {img.dtype} {img.shape}")
    h, w = img.shape
    if multiple > 1 and (h % multiple or w % multiple):
        raise ValueError(f"{what}: {w}x{h} is not a multiple of {multiple} (resize it first)")
    return np.ascontiguousarray(img)


class SiftMatcher:
    """OpenCV SIFT (``cv2.SIFT_create()`` defaults), brute-force L2 ``knnMatch(k=2)`` from image 0
    to image 1, Lowe's ratio test ``d1 < ratio * d2``; ``conf = 1 - d1 / d2``. Keypoints are
    OpenCV's ``KeyPoint.pt`` (OpenCV's pixel-index frame)."""

    def __init__(self, ratio: float = 0.8, name: str = "sift"):
        self.ratio = float(ratio)
        self.name = name
        self._sift = cv2.SIFT_create()
        self._bf = cv2.BFMatcher(cv2.NORM_L2)
        self.last_reported_ms = None

    def match(self, img0: np.ndarray, img1: np.ndarray) -> Matches:
        img0 = check_gray(img0, what="img0")
        img1 = check_gray(img1, what="img1")
        kp0, d0 = self._sift.detectAndCompute(img0, None)
        kp1, d1 = self._sift.detectAndCompute(img1, None)
        if d0 is None or d1 is None or len(kp0) == 0 or len(kp1) < 2:
            return empty_matches()
        k0, k1, conf = [], [], []
        for m in self._bf.knnMatch(d0, d1, k=2):
            if len(m) < 2:
                continue
            a, b = m
            if a.distance < self.ratio * b.distance:
                k0.append(kp0[a.queryIdx].pt)
                k1.append(kp1[a.trainIdx].pt)
                conf.append(1.0 - a.distance / b.distance if b.distance > 0 else 0.0)
        if not k0:
            return empty_matches()
        return (np.asarray(k0, dtype=np.float64), np.asarray(k1, dtype=np.float64),
                np.asarray(conf, dtype=np.float64))


class TorchMatcher:
    """An upstream ``efficientloftr_inference.LoFTR`` (optionally with the MatchGS patch head
    attached by ``matchgs_train.patch_head.attach_head``), run in eval mode under ``torch.no_grad()``.

    Input: ``data = {"image0": t0, "image1": t1}``, tensors [1, 1, H, W] float32 = uint8 / 255 on
    the model's device (H, W multiples of 32). Output: ``data["mkpts0_f"] + offset``,
    ``data["mkpts1_f"] + offset``, ``data["mconf"]``.

    * ``offset``: the model's output frame; default ``model.output_offset`` (set by
      ``arch.Matcher.inference_model``: 3.5), else 0, right for upstream-trained checkpoints
      (see the module docstring).
    * ``threshold``: if given, sets ``model.coarse_matching.thr`` (strict ``conf > thr``; dual
      softmax probability in full mode, raw logit in opt mode). The model is modified in place.
    * A model in train mode is switched to eval for the call and switched back afterwards (the
      trainer can evaluate mid-training).
    """

    def __init__(self, model, offset: Optional[float] = None, threshold: Optional[float] = None,
                 name: str = "torch"):
        self.model = model
        self.offset = float(getattr(model, "output_offset", 0.0) if offset is None else offset)
        self.name = name
        self.last_reported_ms = None
        if threshold is not None:
            model.coarse_matching.thr = float(threshold)

    @property
    def threshold(self) -> float:
        return float(self.model.coarse_matching.thr)

    def match(self, img0: np.ndarray, img1: np.ndarray) -> Matches:
        import torch

        img0 = check_gray(img0, 32, "img0")
        img1 = check_gray(img1, 32, "img1")
        try:
            device = next(self.model.parameters()).device
        except StopIteration:
            device = torch.device("cpu")

        def tensor(img):
            return torch.from_numpy(img.astype(np.float32) / np.float32(255.0))[None, None].to(device)

        data = {"image0": tensor(img0), "image1": tensor(img1)}
        was_training = self.model.training
        self.model.eval()
        try:
            with torch.no_grad(), warnings.catch_warnings():
                # upstream fine matching enters a CUDA autocast context even on CPU
                warnings.filterwarnings("ignore", message=".*autocast.*")
                self.model(data)
        finally:
            if was_training:
                self.model.train()
        k0 = data["mkpts0_f"].detach().double().cpu().numpy().reshape(-1, 2) + self.offset
        k1 = data["mkpts1_f"].detach().double().cpu().numpy().reshape(-1, 2) + self.offset
        conf = data["mconf"].detach().double().cpu().numpy().reshape(-1)
        return k0, k1, conf


class MgwMatcher:
    """The Rust matcher through its CLI: writes both images as PNG into a temporary folder and
    runs ``BINARY match IMG0 IMG1 --weights W --resize none --json OUT [--threads N]
    [--threshold T] [--refine R]`` (``refine``: the CLI's photometric refinement, a patch radius or
    ``none``; the CLI's default when not given) (full mode, the border stored in the weights), then reads the JSON's
    ``matches`` (``x0 y0 x1 y1 confidence``: pixel positions of the network input, which is the
    image itself with ``--resize none``; the CLI applies the model's ``output.offset``).

    ``last_reported_ms`` is the CLI's own ``timings_ms.match`` (network time, excluding process
    start, weight loading and PNG decoding); ``last_timings_ms`` holds all its timings.
    ``binary`` is resolved against the repo root when relative and not found from the cwd.
    """

    def __init__(self, weights: str, binary: str = "target/release/matchgs", threads: Optional[int] = None,
                 threshold: Optional[float] = None, name: Optional[str] = None,
                 timeout_s: float = 600.0, refine: Optional[str] = None):
        self.binary = self._resolve(binary)
        if not os.path.isfile(weights):
            alt = os.path.join(_REPO_ROOT, weights)
            if not os.path.isabs(weights) and os.path.isfile(alt):
                weights = alt
            else:
                raise FileNotFoundError(f"MgwMatcher: weights file not found: {weights}")
        self.weights = os.path.abspath(weights)
        self.threads = threads
        self.threshold = threshold
        self.timeout_s = timeout_s
        self.refine = None if refine is None else str(refine)
        self.name = name or f"mgw:{os.path.basename(weights)}"
        self.last_reported_ms: Optional[float] = None
        self.last_timings_ms: dict = {}
        # Share of the dense fine FPN work the last call computed (both images; the CLI's
        # `fine_fpn_work`, which the sparse fine stage keeps under 1).
        self.last_fpn_work: Optional[float] = None

    @staticmethod
    def _resolve(binary: str) -> str:
        cands = [binary]
        if not os.path.isabs(binary):
            cands.append(os.path.join(_REPO_ROOT, binary))
        for c in cands:
            if os.path.isfile(c) and os.access(c, os.X_OK):
                return os.path.abspath(c)
        found = shutil.which(binary)
        if found:
            return found
        raise FileNotFoundError(
            f"MgwMatcher: the matchgs binary was not found at {binary!r} (also tried the repo root "
            f"{_REPO_ROOT}); build it with `cargo build --release -p matchgs` or pass binary=...")

    def match(self, img0: np.ndarray, img1: np.ndarray) -> Matches:
        img0 = check_gray(img0, 32, "img0")
        img1 = check_gray(img1, 32, "img1")
        with tempfile.TemporaryDirectory(prefix="mgw_eval_") as tmp:
            p0, p1, out = (os.path.join(tmp, n) for n in ("img0.png", "img1.png", "out.json"))
            if not (cv2.imwrite(p0, img0) and cv2.imwrite(p1, img1)):
                raise RuntimeError("MgwMatcher: cannot write temporary PNGs")
            cmd = [self.binary, "match", p0, p1, "--weights", self.weights, "--resize", "none", "--json", out]
            if self.threads is not None:
                cmd += ["--threads", str(int(self.threads))]
            if self.threshold is not None:
                cmd += ["--threshold", repr(float(self.threshold))]
            if self.refine is not None:
                cmd += ["--refine", self.refine]
            r = subprocess.run(cmd, capture_output=True, text=True, timeout=self.timeout_s)
            if r.returncode != 0:
                raise RuntimeError(f"MgwMatcher: `{' '.join(cmd)}` failed (exit {r.returncode}):\n"
                                   f"{r.stderr.strip() or r.stdout.strip()}")
            with open(out) as f:
                doc = json.load(f)
        for key, img in (("image0", img0), ("image1", img1)):
            meta = doc.get(key, {})
            if (meta.get("network_width"), meta.get("network_height")) != (img.shape[1], img.shape[0]):
                raise RuntimeError(f"MgwMatcher: the CLI resized {key} ({meta}); expected --resize none")
        self.last_timings_ms = dict(doc.get("timings_ms", {}))
        self.last_reported_ms = self.last_timings_ms.get("match")
        work = [w for w in doc.get("fine_fpn_work") or [] if w is not None]
        self.last_fpn_work = float(np.mean(work)) if work else None
        ms = doc.get("matches", [])
        if not ms:
            return empty_matches()
        a = np.array([[m["x0"], m["y0"], m["x1"], m["y1"], m["confidence"]] for m in ms], dtype=np.float64)
        return a[:, 0:2], a[:, 2:4], a[:, 4].copy()


def fpn_work(matcher) -> Optional[float]:
    """The share of the dense fine FPN work `matcher`'s last call computed (None: not ours)."""
    return getattr(matcher, "last_fpn_work", None)


def timed_match(matcher, img0: np.ndarray, img1: np.ndarray):
    """``(k0, k1, conf, wall_ms, reported_ms)``, with shapes normalised to [N,2], [N,2], [N]."""
    t = time.perf_counter()
    k0, k1, conf = matcher.match(img0, img1)
    wall = (time.perf_counter() - t) * 1e3
    k0 = np.asarray(k0, dtype=np.float64).reshape(-1, 2)
    k1 = np.asarray(k1, dtype=np.float64).reshape(-1, 2)
    conf = np.asarray(conf, dtype=np.float64).reshape(-1)
    if not (len(k0) == len(k1) == len(conf)):
        raise RuntimeError(f"{matcher.name}: inconsistent output lengths {len(k0)}, {len(k1)}, {len(conf)}")
    return k0, k1, conf, wall, getattr(matcher, "last_reported_ms", None)
