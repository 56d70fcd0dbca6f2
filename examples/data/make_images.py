"""Writes the example image pair of examples/data/ from scikit-image's bundled Middlebury
Motorcycle stereo pair (skimage.data.stereo_motorcycle(), colour, 741x500).

Both views are downscaled by 2 with PIL's bilinear resize (to 370x250, deliberately not a
multiple of 32 so that `matchgs match` exercises its default resize). The left view is saved as
an RGB PNG (pair_a.png, so the quick start exercises the grayscale conversion), the right view
as an 8-bit grayscale PNG (pair_b.png, ITU-R 601-2 luma by PIL).

    ~/.venvs/ref/bin/python examples/data/make_images.py
"""
from pathlib import Path

import numpy as np
from PIL import Image
import skimage.data

out = Path(__file__).resolve().parent
left, right, _disp = skimage.data.stereo_motorcycle()
size = (left.shape[1] // 2, left.shape[0] // 2)
Image.fromarray(np.asarray(left)).resize(size, Image.BILINEAR).save(out / "pair_a.png", optimize=True)
Image.fromarray(np.asarray(right)).resize(size, Image.BILINEAR).convert("L").save(out / "pair_b.png", optimize=True)
print("wrote", out / "pair_a.png", out / "pair_b.png", size)
