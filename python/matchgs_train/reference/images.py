"""Real grayscale images for calibration and fixtures, all from the scikit-image wheel (offline).

Sizes are given as (height, width). Every image returned for the network is uint8; the network
input is ``uint8 / 255`` as float32 (what the PNG fixtures hold), with no other normalisation.
"""
from __future__ import annotations

import math
from typing import Tuple

import numpy as np
import torch
import skimage.data
from skimage.color import rgb2gray
from skimage.transform import ProjectiveTransform, resize, warp

CALIBRATION_SOURCES = ("camera", "astronaut", "coffee", "chelsea", "coins", "rocket", "moon", "brick")


def to_gray_float(img: np.ndarray) -> np.ndarray:
    """float64 in [0, 1], 2-D."""
    if img.ndim == 3:
        return rgb2gray(img[..., :3])
    return img.astype(np.float64) / 255.0


def center_crop_to_aspect(img: np.ndarray, size: Tuple[int, int]):
    """Largest centred crop with the aspect ratio of ``size``; returns (crop, (y0, x0, h, w))."""
    H, W = img.shape[:2]
    th, tw = size
    if W * th > H * tw:  # too wide
        w = int(round(H * tw / th))
        h = H
    else:
        h = int(round(W * th / tw))
        w = W
    y0, x0 = (H - h) // 2, (W - w) // 2
    return img[y0:y0 + h, x0:x0 + w], (y0, x0, h, w)


def crop_resize_gray(img: np.ndarray, size: Tuple[int, int]):
    """Grayscale float [0,1] -> centred aspect crop -> anti-aliased bilinear resize to ``size``."""
    g = to_gray_float(img)
    c, box = center_crop_to_aspect(g, size)
    r = resize(c, size, order=1, mode="reflect", anti_aliasing=True, preserve_range=True)
    return r, box


def quantize(img: np.ndarray) -> np.ndarray:
    return np.clip(np.round(img * 255.0), 0, 255).astype(np.uint8)


def to_tensor(img_u8: np.ndarray) -> torch.Tensor:
    """[1,1,H,W] float32 = uint8 / 255."""
    return torch.from_numpy(img_u8.astype(np.float32) / np.float32(255.0))[None, None].contiguous()


def calibration_batch(size: Tuple[int, int]) -> torch.Tensor:
    """[N,1,H,W] float32 batch of bundled photographs for BatchNorm calibration."""
    ims = []
    for name in CALIBRATION_SOURCES:
        r, _ = crop_resize_gray(getattr(skimage.data, name)(), size)
        ims.append(to_tensor(quantize(r)))
    return torch.cat(ims, 0)


def homography_matrix(size0: Tuple[int, int], size1: Tuple[int, int], angle_deg=10.0, scale=0.92,
                      shift=(0.03, -0.02), persp=(0.12, -0.08)) -> np.ndarray:
    """A fixed mild homography mapping image-0 pixel coordinates (x=col, y=row, pixel centres at
    integers) to image-1 pixel coordinates: rotation + scale about the centre, a small shift
    (fractions of the size), a small perspective term (per unit of normalised coordinate), then a
    rescale to image 1's size."""
    h0, w0 = size0
    h1, w1 = size1
    cx, cy = (w0 - 1) / 2.0, (h0 - 1) / 2.0
    a = math.radians(angle_deg)
    T0 = np.array([[1, 0, -cx], [0, 1, -cy], [0, 0, 1]], dtype=np.float64)
    N = np.diag([2.0 / w0, 2.0 / h0, 1.0])  # centred pixels -> about [-1, 1]
    P = np.array([[1, 0, 0], [0, 1, 0], [persp[0], persp[1], 1]], dtype=np.float64)
    RS = np.array([[scale * math.cos(a), -scale * math.sin(a), shift[0] * 2],
                   [scale * math.sin(a), scale * math.cos(a), shift[1] * 2],
                   [0, 0, 1]], dtype=np.float64)
    Ninv = np.linalg.inv(N)
    T1 = np.array([[1, 0, cx], [0, 1, cy], [0, 0, 1]], dtype=np.float64)
    S1 = np.diag([w1 / w0, h1 / h0, 1.0])
    Hm = S1 @ T1 @ Ninv @ P @ RS @ N @ T0
    # keep the image-1 centre convention: pixel centres scale as (x+0.5)*s-0.5
    C = np.array([[1, 0, 0.5 * (w1 / w0) - 0.5], [0, 1, 0.5 * (h1 / h0) - 0.5], [0, 0, 1]])
    Hm = C @ Hm
    return Hm / Hm[2, 2]


def homography_pair(source: str, size0: Tuple[int, int], size1: Tuple[int, int] | None = None):
    """(img0_u8, img1_u8, info). img0 = photograph, img1 = img0 warped by a fixed homography
    (bilinear, zero fill outside)."""
    size1 = size1 or size0
    r, box = crop_resize_gray(getattr(skimage.data, source)(), size0)
    img0 = quantize(r)
    Hm = homography_matrix(size0, size1)
    src = img0.astype(np.float64) / 255.0
    # warp() wants the map from output (image-1) coordinates to input (image-0) coordinates.
    w = warp(src, ProjectiveTransform(np.linalg.inv(Hm)), output_shape=size1, order=1,
             mode="constant", cval=0.0, preserve_range=True)
    img1 = quantize(w)
    info = {
        "kind": "homography",
        "source": f"skimage.data.{source}() -> grayscale, centre crop (y0,x0,h,w)={list(box)}, "
                  f"anti-aliased bilinear resize, rounded to uint8",
        "image1": "image0 warped by H (skimage.transform.warp, order=1, zero fill), rounded to uint8",
        "H_0to1": Hm.tolist(),
        "H_convention": "homogeneous pixel coords (x=col, y=row), pixel centres at integers: "
                        "[x1,y1,1]^T ~ H_0to1 @ [x0,y0,1]^T",
    }
    return img0, img1, info


def motorcycle_pair(size: Tuple[int, int]):
    """The Middlebury Motorcycle stereo pair bundled with scikit-image, grayscale, centre-cropped to
    the aspect of ``size`` and downscaled. Returns (img0_u8=left, img1_u8=right, info)."""
    left, right, disp = skimage.data.stereo_motorcycle()
    r0, box = crop_resize_gray(left, size)
    r1, box1 = crop_resize_gray(right, size)
    assert box == box1
    info = {
        "kind": "stereo",
        "source": f"skimage.data.stereo_motorcycle() left/right, shape {list(left.shape)}, grayscale, "
                  f"centre crop (y0,x0,h,w)={list(box)}, anti-aliased bilinear resize to "
                  f"{list(size)} (h,w), rounded to uint8",
        "scale_x": size[1] / box[3],
        "scale_y": size[0] / box[2],
    }
    return quantize(r0), quantize(r1), info
