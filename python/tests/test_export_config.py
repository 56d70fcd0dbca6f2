"""matchgs_train.tools.export_state_dict carries the hyperparameters tensor shapes cannot show into the
safetensors metadata, and `matchgs convert` reads them (no torch needed: the config helpers work
on plain dicts, and the round trip writes safetensors with numpy)."""
from __future__ import annotations

import json
import os
import subprocess
import tempfile
from types import SimpleNamespace

import pytest

from matchgs_train.tools import export_state_dict as X

_REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
_FIXTURE = os.path.join(_REPO, "fixtures", "parity", "small_a_motorcycle")

# Upstream's yacs config as a Lightning checkpoint stores it (upper case, under LOFTR).
_YACS = {"LOFTR": {"COARSE": {"NHEAD": 4, "LAYER_NAMES": ["self", "cross", "self", "cross"], "AGG_SIZE0": 4,
                              "AGG_SIZE1": 4, "ROPE": True, "NPE": [832, 832, 832, 832], "D_MODEL": 48},
                   "MATCH_COARSE": {"THR": 0.2, "BORDER_RM": 2, "DSMAX_TEMPERATURE": 0.1, "TRAIN_COARSE_PERCENT": 0.2},
                   "MATCH_FINE": {"LOCAL_REGRESS_TEMPERATURE": 10.0, "LOCAL_REGRESS_SLICEDIM": 8}},
         "TRAINER": {"SEED": 66}}


def _args(**kw):
    base = dict(nhead=None, layers=None, agg_size1=None, npe=None, output_offset=None)
    base.update(kw)
    return SimpleNamespace(**base)


def test_lightning_hyper_parameters_are_found_and_lowered():
    ckpt = {"state_dict": {}, "hyper_parameters": {"config": _YACS}}
    cfg = X.select(X.find_config(ckpt))
    assert cfg["coarse"]["nhead"] == 4 and cfg["coarse"]["layer_names"][1] == "cross"
    assert cfg["match_coarse"] == {"thr": 0.2, "border_rm": 2, "dsmax_temperature": 0.1}
    assert "d_model" not in cfg["coarse"] and "trainer" not in cfg  # only what convert reads


# zju3dv LoFTR's yacs config (`outdoor_ds` with temp_bug_fix), as its Lightning checkpoints store it.
_LOFTR_YACS = {"LOFTR": {"BACKBONE_TYPE": "ResNetFPN", "RESOLUTION": (8, 2), "FINE_WINDOW_SIZE": 5,
                         "FINE_CONCAT_COARSE_FEAT": True,
                         "COARSE": {"D_MODEL": 256, "NHEAD": 8, "LAYER_NAMES": ["self", "cross"] * 4,
                                    "ATTENTION": "linear", "TEMP_BUG_FIX": True},
                         "MATCH_COARSE": {"THR": 0.2, "BORDER_RM": 2, "MATCH_TYPE": "dual_softmax",
                                          "DSMAX_TEMPERATURE": 0.1},
                         "FINE": {"D_MODEL": 128, "NHEAD": 8, "LAYER_NAMES": ["self", "cross"]}}}


def test_loftr_hyper_parameters_are_kept_for_convert():
    cfg = X.select(X.find_config({"state_dict": {}, "hyper_parameters": {"config": _LOFTR_YACS}}))
    assert cfg["fine_window_size"] == 5 and cfg["coarse"]["temp_bug_fix"] is True
    assert cfg["fine"] == {"nhead": 8, "layer_names": ["self", "cross"]}
    assert cfg["match_coarse"]["match_type"] == "dual_softmax"
    assert "attention" not in cfg["coarse"] and "resolution" not in cfg  # only what convert reads
    merged = X.merge(cfg, X.overrides(_args(output_offset=0.0)))
    assert merged["fine_window_size"] == 5 and merged["matchgs"] == {"output_offset": 0.0}


def test_a_config_beside_the_state_dict_and_explicit_arguments():
    ckpt = {"model": {}, "config": {"coarse": {"nhead": 2}}}
    assert X.find_config(ckpt) == {"coarse": {"nhead": 2}}
    assert X.find_config({"state_dict": {}}) is None
    merged = X.merge(X.select(X.find_config(ckpt)), X.overrides(_args(nhead=6, npe="640,640,480,480", output_offset=3.5)))
    assert merged == {"coarse": {"nhead": 6, "npe": [640, 640, 480, 480]}, "matchgs": {"output_offset": 3.5}}


def test_the_metadata_written_here_is_what_convert_reads(matchgs_bin):
    np = pytest.importorskip("numpy")
    st_numpy = pytest.importorskip("safetensors.numpy")
    tensors = st_numpy.load_file(os.path.join(_FIXTURE, "weights.safetensors"))
    ckpt = {"state_dict": {}, "hyper_parameters": {"config": _YACS}}
    config = X.merge(X.select(X.find_config(ckpt)), X.overrides(_args(output_offset=0.0)))
    config["matchgs"].update(fine_centred_window=False, fine_mutual_pick=False, opt_threshold=25.0)
    with tempfile.TemporaryDirectory() as d:
        st, mgw = os.path.join(d, "m.safetensors"), os.path.join(d, "m.mgw")
        st_numpy.save_file({k: np.ascontiguousarray(v) for k, v in tensors.items()}, st,
                           metadata={"format": "pt", X.CONFIG_KEY: X.json_line(config)})
        r = subprocess.run([matchgs_bin, "convert", st, mgw, "--strict"], capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
        assert "assumed" not in r.stderr
        assert "4 heads" in r.stdout
        r = subprocess.run([matchgs_bin, "inspect", mgw], capture_output=True, text=True)
        assert "assumed" not in r.stdout
        # without the metadata, convert says what it assumed
        st_numpy.save_file({k: np.ascontiguousarray(v) for k, v in tensors.items()}, st)
        r = subprocess.run([matchgs_bin, "convert", st, mgw], capture_output=True, text=True)
        assert r.returncode == 0 and "convert: assumed coarse.nhead = 1" in r.stderr, r.stderr
    assert json.loads(X.json_line(config))["coarse"]["nhead"] == 4
