"""What the protocols share: image conversion to the network input, the pixel-centre rescale of
keypoints, method names, the progress lines, and the RANSAC input-order count."""
from __future__ import annotations

import sys
from typing import List, Tuple

import cv2
import numpy as np

RANSAC_ORDERS = 10                           # extra RANSAC runs per pair, on shuffled input orders


def to_gray_u8(img: np.ndarray) -> np.ndarray:
    """RGB(A) or gray image -> uint8 gray: ``round(skimage.color.rgb2gray(rgb) * 255)`` for colour
    (ITU-R 709 luma of the [0, 1] values), the image itself for uint8 gray."""
    img = np.asarray(img)
    if img.ndim == 2:
        if img.dtype == np.uint8:
            return img.copy()
        g = img.astype(np.float64)
        if np.issubdtype(img.dtype, np.integer):
            g = g / np.iinfo(img.dtype).max
        return np.clip(np.round(g * 255.0), 0, 255).astype(np.uint8)
    from skimage.color import rgb2gray

    return np.clip(np.round(rgb2gray(img[..., :3]) * 255.0), 0, 255).astype(np.uint8)


def resize_u8(img: np.ndarray, w: int, h: int) -> np.ndarray:
    """``cv2.resize`` to (w, h): INTER_AREA when shrinking (both sides), INTER_LINEAR otherwise."""
    if img.shape[1] == w and img.shape[0] == h:
        return img.copy()
    interp = cv2.INTER_AREA if (w <= img.shape[1] and h <= img.shape[0]) else cv2.INTER_LINEAR
    return cv2.resize(img, (w, h), interpolation=interp)


def to_original(k: np.ndarray, src_wh: Tuple[int, int], dst_wh: Tuple[int, int]) -> np.ndarray:
    """Pixel-centre rescale of pixel-index keypoints from a ``src_wh`` image to ``dst_wh``:
    ``x' = (x + 0.5) * W'/W - 0.5`` (same for y)."""
    s = np.array([dst_wh[0] / src_wh[0], dst_wh[1] / src_wh[1]])
    return (np.asarray(k, dtype=np.float64) + 0.5) * s[None] - 0.5


def unique_names(matchers) -> List[str]:
    names, seen = [], {}
    for m in matchers:
        n = str(getattr(m, "name", type(m).__name__))
        if n in seen:
            seen[n] += 1
            n = f"{n}#{seen[n]}"
        else:
            seen[n] = 1
        names.append(n)
    return names


def mean_skip_none(v) -> float:
    v = [x for x in v if x is not None]
    return float(np.mean(v)) if v else float("nan")


def median_skip_none(v) -> float:
    v = np.asarray([x for x in v if x is not None], dtype=np.float64)
    return float(np.median(v)) if v.size else float("nan")


class Progress:
    """One line per pair on stderr (tqdm's ``write`` if tqdm is installed, so bars stay intact)."""

    def __init__(self, label: str, total: int, verbose: bool):
        self.label, self.total, self.verbose, self.k = label, total, verbose, 0
        try:
            from tqdm import tqdm  # type: ignore

            self._write = tqdm.write
        except Exception:  # noqa: BLE001
            self._write = None

    def __call__(self, text: str) -> None:
        self.k += 1
        if not self.verbose:
            return
        line = f"[{self.label} {self.k}/{self.total}] {text}"
        if self._write is not None:
            self._write(line, file=sys.stderr)
        else:
            print(line, file=sys.stderr, flush=True)
