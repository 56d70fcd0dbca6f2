"""Read a ``.mgw`` weights file into numpy (``weights-format/FORMAT.md``), so that training can
start from a shipped model whose PyTorch checkpoint is not at hand (``train --init FILE.mgw``).

This is a small reader for tooling: it checks what it relies on (magic, version, lengths,
bounds, checksums) and names what is wrong; ``weights-format/src/reader.rs`` stays the normative
reader. int8 tensors come back dequantised (``q * scale``), f16 widened to f32.
"""
from __future__ import annotations

import struct
from typing import Dict, Tuple

import numpy as np

MAGIC = b"\x89MGW\r\n\x1a\n"
DTYPES = {1: (np.float32, 4), 2: (np.float16, 2), 3: (np.int8, 1)}

# Config keys (FORMAT.md, "Config section"): name and kind (1 u32, 2 f32, 3 u64).
CONFIG_KEYS = {
    0x00000043: "match.opt_threshold", 0x00000054: "head.d2", 0x00000060: "output.offset",
    0x80000001: "arch",
    0x80000010: "backbone.blocks.0", 0x80000011: "backbone.blocks.1", 0x80000012: "backbone.blocks.2",
    0x80000013: "backbone.blocks.3", 0x80000014: "backbone.width.0", 0x80000015: "backbone.width.1",
    0x80000016: "backbone.width.2", 0x80000017: "backbone.width.3",
    0x80000020: "coarse.d_model", 0x80000021: "coarse.nhead", 0x80000022: "coarse.layer_count",
    0x80000023: "coarse.layer_kinds", 0x80000024: "coarse.agg_size0", 0x80000025: "coarse.agg_size1",
    0x80000026: "coarse.mlp_hidden", 0x80000027: "coarse.rope", 0x80000028: "coarse.npe.0",
    0x80000029: "coarse.npe.1", 0x8000002A: "coarse.npe.2", 0x8000002B: "coarse.npe.3",
    0x80000030: "fine.window", 0x80000031: "fine.regress_slice_dim", 0x80000032: "fine.regress_temperature",
    0x80000033: "fine.centred_window", 0x80000034: "fine.mutual_pick",
    0x80000040: "match.dsmax_temperature", 0x80000041: "match.threshold", 0x80000042: "match.border_rm",
    0x80000050: "head.present", 0x80000051: "head.transformed_dim", 0x80000052: "head.hidden_dim",
    0x80000053: "head.embed_dim",
}


class MgwError(ValueError):
    pass


def _crc32c_table():
    t = []
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ 0x82F63B78 if c & 1 else c >> 1
        t.append(c)
    return t


_T = _crc32c_table()


def crc32c(data: bytes) -> int:
    c = 0xFFFFFFFF
    for b in data:
        c = _T[(c ^ b) & 0xFF] ^ (c >> 8)
    return c ^ 0xFFFFFFFF


def read_mgw(path: str, verify: bool = False) -> Tuple[Dict[str, float], Dict[str, np.ndarray]]:
    """``(config, tensors)``: config values by name (unknown optional keys skipped); tensors as
    float32 arrays by name. ``verify`` also checks every data checksum (pure Python: slow)."""
    buf = open(path, "rb").read()

    def fail(what: str):
        raise MgwError(f"{path}: {what}")

    if len(buf) < 64 or buf[:8] != MAGIC:
        fail("not a .mgw file (bad magic)")
    major, _minor, header_len = struct.unpack_from("<HHI", buf, 8)
    if major != 1 or header_len != 64:
        fail(f"unsupported version {major} / header length {header_len}")
    flags_req, _opt, file_len, n_t, n_k, data_offset, meta_crc = struct.unpack_from("<QQQIIQI", buf, 16)
    if flags_req:
        fail(f"unknown required flags {flags_req:#x}")
    if file_len != len(buf):
        fail(f"file_len {file_len} but the file has {len(buf)} bytes (truncated?)")
    if n_t > 65536 or n_k > 4096:
        fail(f"{n_t} tensors / {n_k} config records exceed the limits")
    meta_end = 64 + 160 * n_t + 16 * n_k
    if data_offset != (meta_end + 63) // 64 * 64 or data_offset > len(buf):
        fail(f"data_offset {data_offset} does not follow the directory")
    meta = bytearray(buf[:data_offset])
    meta[56:60] = b"\0\0\0\0"
    if crc32c(bytes(meta)) != meta_crc:
        fail("metadata checksum mismatch")
    config: Dict[str, float] = {}
    for k in range(n_k):
        key, kind, value = struct.unpack_from("<IIQ", buf, 64 + 160 * n_t + 16 * k)
        name = CONFIG_KEYS.get(key)
        if name is None:
            if key & 0x80000000:
                fail(f"unknown required config key {key:#010x} (a newer writer?)")
            continue
        config[name] = struct.unpack("<f", struct.pack("<I", value & 0xFFFFFFFF))[0] if kind == 2 else int(value)
    tensors: Dict[str, np.ndarray] = {}
    for t in range(n_t):
        e = 64 + 160 * t
        name = buf[e:e + 64].split(b"\0", 1)[0].decode("utf-8")
        dtype, _quant, rank = buf[e + 64], buf[e + 65], buf[e + 66]
        data_crc = struct.unpack_from("<I", buf, e + 68)[0]
        dims = struct.unpack_from("<6Q", buf, e + 72)[:rank]
        off, length, s_off, s_len = struct.unpack_from("<QQQQ", buf, e + 120)
        if dtype not in DTYPES:
            fail(f"tensor {name}: unknown dtype {dtype}")
        np_t, size = DTYPES[dtype]
        n = int(np.prod(dims)) if rank else 1
        if length != n * size or off + length > len(buf):
            fail(f"tensor {name}: data region [{off}, {off + length}) does not hold {dims} {np_t.__name__}")
        raw = buf[off:off + length]
        if verify and crc32c(raw) != data_crc:
            fail(f"tensor {name}: data checksum mismatch")
        a = np.frombuffer(raw, dtype=np_t).astype(np.float32).reshape(dims)
        if dtype == 3:
            if s_len != 4 * dims[0] or s_off + s_len > len(buf):
                fail(f"tensor {name}: int8 scales region is not {dims[0]} f32")
            scales = np.frombuffer(buf[s_off:s_off + s_len], dtype=np.float32)
            a = a * scales.reshape((-1,) + (1,) * (rank - 1))
        tensors[name] = a
    return config, tensors


def arch_of(config: Dict[str, float]) -> dict:
    """The trainer's architecture dict (``arch.ROBOT``'s keys) of a file's config; its head holds
    ``transformed`` (= d2 + d3), ``d2`` (None if the file does not say), ``embed_dim`` and
    ``out_dim``. The backbone is in deploy form (``backbone_deploy``): a ``.mgw`` holds the fused
    RepVGG convolutions only."""
    if config.get("arch") != 1:
        raise MgwError(f"architecture {config.get('arch')} is not EfficientLoFTR")
    if config["backbone.blocks.0"] != 1:
        raise MgwError("backbone.layer0 must have one block")
    n = config["coarse.layer_count"]
    kinds = config["coarse.layer_kinds"]
    arch = dict(num_blocks=[config[f"backbone.blocks.{i}"] for i in (1, 2, 3)],
                block_dims=[config[f"backbone.width.{i}"] for i in (1, 2, 3)],
                nhead=config["coarse.nhead"],
                layer_names=["cross" if kinds >> i & 1 else "self" for i in range(n)],
                npe=[config[f"coarse.npe.{i}"] for i in range(4)],
                head=None, fine_centred=bool(config.get("fine.centred_window", 0)),
                fine_mutual_pick=bool(config.get("fine.mutual_pick", 0)),
                regress_temperature=float(config["fine.regress_temperature"]), backbone_deploy=True)
    if config["backbone.width.0"] != arch["block_dims"][0]:
        raise MgwError("backbone.width.0 differs from backbone.width.1 (the trainer builds them equal)")
    if config.get("head.present"):  # the d2 / d3 split of ``transformed`` is known where head.d2 > 0
        arch["head"] = dict(transformed=config["head.transformed_dim"], d2=config.get("head.d2") or None,
                            embed_dim=config["head.hidden_dim"], out_dim=config["head.embed_dim"])
    return arch
