"""Offline evaluation protocols for MatchGS matchers (python/matchgs_train/EVAL.md), one module each.

Every protocol takes a list of matchers (``matchgs_train.matchers``) and runs them on exactly the
same inputs in the same run:

* :func:`eval_motorcycle` (``stereo``)  Middlebury 2014 Motorcycle (scikit-image): GT disparity
  PCK/EPE and the relative pose error against the calibrated rig.
* :func:`eval_homography` (``homography``)  HPatches-style synthetic homographies of held-out
  scikit-image photos: corner-error AUC@3/5/10 px.
* :func:`eval_dataset` (``pose``)  relative pose AUC@5/10/20 (LoFTR protocol) on a
  ``matchgs datagen`` dataset folder; :func:`eval_strecha` the same on a Strecha scene with
  ground-truth cameras, pairs ``(i, i+1..3)`` at 640x416 (development only: never trained on).

:func:`evaluate_all` (``report``) runs several of them and returns one JSON-able dict;
:func:`to_markdown` renders it. CLI (``cli``): ``python -m matchgs_train.evaluate --help``.
"""
from .common import RANSAC_ORDERS, resize_u8, to_gray_u8, to_original
from .homography import (BIAS_RANGE, GAIN_RANGE, GAMMA_RANGE, HOMOGRAPHY_PHOTOS, HOMOGRAPHY_SEED, HOMOGRAPHY_SIZE,
                         NOISE_SIGMA, PERSPECTIVE_FRAC, RANSAC_MAX_MATCHES, ROTATION_DEG, SCALE_RANGE,
                         TRANSLATION_FRAC, eval_homography, homography_pair, homography_pairs, load_photo, pair_rng,
                         photometric, random_homography)
from .pose import (EPI_THR, POSE_AUC_DEG, STRECHA_GAPS, STRECHA_SIZE, eval_dataset, eval_strecha, load_dataset,
                   load_strecha, scale_intrinsics)
from .report import evaluate_all, json_safe, machine_info, to_markdown
from .stereo import (MOTORCYCLE_CALIB, MOTORCYCLE_SIZE, eval_motorcycle, motorcycle_data, motorcycle_K,
                     motorcycle_T_0to1)

__all__ = [
    "RANSAC_ORDERS", "resize_u8", "to_gray_u8", "to_original",
    "MOTORCYCLE_SIZE", "MOTORCYCLE_CALIB", "motorcycle_data", "motorcycle_K", "motorcycle_T_0to1", "eval_motorcycle",
    "HOMOGRAPHY_SIZE", "HOMOGRAPHY_PHOTOS", "HOMOGRAPHY_SEED", "ROTATION_DEG", "SCALE_RANGE", "TRANSLATION_FRAC",
    "PERSPECTIVE_FRAC", "GAMMA_RANGE", "GAIN_RANGE", "BIAS_RANGE", "NOISE_SIGMA", "RANSAC_MAX_MATCHES",
    "load_photo", "random_homography", "photometric", "homography_pair", "homography_pairs", "pair_rng",
    "eval_homography", "EPI_THR", "POSE_AUC_DEG", "load_dataset", "scale_intrinsics", "eval_dataset",
    "STRECHA_GAPS", "STRECHA_SIZE", "load_strecha", "eval_strecha",
    "evaluate_all", "json_safe", "to_markdown", "machine_info",
]
