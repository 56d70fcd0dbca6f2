"""Shared helpers for the MatchGS reference tooling (development only; never needed by CI).

The reference is the unmodified upstream EfficientLoFTR code shipped as the PyPI package
``efficientloftr-inference`` (0.1.1, = zju3dv/EfficientLoFTR @ ffd4a464).
"""
from .model import (  # noqa: F401
    CONDITIONING,
    DEFAULT_SEED,
    KEY_PREFIX,
    VARIANTS,
    architecture,
    build_model,
    calibrate_batchnorm,
    deploy_form,
    make_config,
    state_dict_training_form,
    versions,
)
from .images import (  # noqa: F401
    calibration_batch,
    homography_pair,
    motorcycle_pair,
    to_tensor,
)

__all__ = [
    "CONDITIONING", "DEFAULT_SEED", "KEY_PREFIX", "VARIANTS", "architecture", "build_model", "calibrate_batchnorm",
    "deploy_form", "make_config", "state_dict_training_form", "versions", "calibration_batch",
    "homography_pair", "motorcycle_pair", "to_tensor",
]
