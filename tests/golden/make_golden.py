#!/usr/bin/env python3
"""Golden-file generator for the OpenVLA-7B C++ engine.

Builds an INDEPENDENT reference of the OpenVLA inference path from public
libraries only (timm + transformers + torch), with random weights, and writes
  * a tiny checkpoint in the exact openvla-7b HF layout (BF16 safetensors,
    gzipped) plus its config.json,
  * per-case golden tensors (float32 reference, gzipped safetensors),
  * MANIFEST.txt (sizes + sha256) and cases.json,
and, with --manifest, the full-size openvla-7b tensor-name/shape manifest built
on the META device (no weights are materialised).

None of the project's own code is used.  Spec references (§x.y) point to
shared/docs/openvla-spec.md.

Usage (CPU is enough, ~30 s; the pinned environment is made by
tests/golden/install-reference.sh):
    "$VENV/bin/python" tests/golden/make_golden.py --out tests/golden/data/v2 \
        --manifest tests/golden/data/openvla7b_manifest.json

The output is a deterministic function of the seed and the library versions:
the CPU numerics are pinned to one thread and (on x86-64) to the AVX2 kernels of
OpenBLAS, ATen and oneDNN, below, before numpy or torch is loaded.

Only numpy/json/gzip/... are imported at module level so that the pure helpers
(safetensors writer, bf16 rounding, images, action decoding) can be unit-tested
without torch (see tests/golden/test_make_golden_helpers.py).
"""

from __future__ import annotations

import argparse
import gzip
import hashlib
import io
import json
import math
import os
import re
import struct
import sys
import time
import zlib
from collections import OrderedDict


def _pin_cpu_numerics():
    """Environment that makes the float32 reference bit-reproducible on any
    x86-64 machine with AVX2: one thread (the reduction order of a threaded
    GEMM depends on the thread count) and fixed kernel choices (OpenBLAS,
    ATen and oneDNN otherwise pick AVX-512 kernels where the CPU has them).
    Returns what was set; applied before numpy/torch load their libraries."""
    import platform
    pinned = OrderedDict((k, "1") for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS",
                                              "MKL_NUM_THREADS"))
    avx2 = False
    if platform.machine() in ("x86_64", "AMD64"):
        try:
            with open("/proc/cpuinfo") as f:
                avx2 = " avx2" in f.read()
        except OSError:
            pass
    if avx2:
        pinned.update([("OPENBLAS_CORETYPE", "Haswell"), ("ATEN_CPU_CAPABILITY", "avx2"),
                       ("ONEDNN_MAX_CPU_ISA", "AVX2"), ("DNNL_MAX_CPU_ISA", "AVX2")])
    os.environ.update(pinned)
    return pinned


PINNED_ENV = _pin_cpu_numerics()

import numpy as np  # noqa: E402  (after the environment above)

GOLDEN_FORMAT_VERSION = "2"

# ----------------------------------------------------------------------------
# Fixed dimensions of the tiny model (chosen by the issue; do not change
# without bumping the golden directory version).
# ----------------------------------------------------------------------------
IMG = 224
PATCH = 14
NUM_PATCHES = (IMG // PATCH) ** 2  # 256

DINO = dict(embed_dim=64, depth=4, num_heads=4, mlp_hidden=256, class_token=True,
            num_registers=4, layer_scale=True)
SIGLIP = dict(embed_dim=96, depth=4, num_heads=4, mlp_hidden=384, class_token=False,
              num_registers=0, layer_scale=False)
for _c in (DINO, SIGLIP):
    _c["taken_block"] = _c["depth"] - 2          # second-to-last block (§2.2/§2.3)
FUSED = DINO["embed_dim"] + SIGLIP["embed_dim"]  # 160

LLM = dict(hidden_size=64, intermediate_size=172, num_hidden_layers=3,
           num_attention_heads=2, num_key_value_heads=2, head_dim=32,
           vocab_size=32064, rms_norm_eps=1e-6, rope_theta=10000.0,
           max_position_embeddings=2048, hidden_act="silu",
           tie_word_embeddings=False, bos_token_id=1, eos_token_id=2,
           pad_token_id=32000, attention_bias=False, mlp_bias=False)

# openvla-7b constants (§6, §7.3)
PAD_TO_MULTIPLE_OF = 64
N_ACTION_BINS = 256
ACTION_DIM = 7
TOKEN_29871 = 29871

# Real timm ids of the openvla-7b towers (§2.2, §2.3, §7.3)
DINO_TIMM_ID = "vit_large_patch14_reg4_dinov2.lvd142m"
SIGLIP_TIMM_ID = "vit_so400m_patch14_siglip_224"

# Effective (bf16-rounded) normalisation constants (§1.2)
DINO_MEAN = (0.484375, 0.455078125, 0.40625)
DINO_STD = (0.228515625, 0.2236328125, 0.224609375)
SIGLIP_MEAN = (0.5, 0.5, 0.5)
SIGLIP_STD = (0.5, 0.5, 0.5)

EXPECTED_7B_PARAMS = 7_541_237_184  # §7.1

PROMPT_TEMPLATE = "In: What action should the robot take to {instruction}?\nOut:"

# Llama-2 token ids of spec §5 (recorded with transformers 4.40.1, BOS first,
# trailing 29871 included).  The golden ids come from the reference tokenizer
# (below); these recorded vectors are asserted against it.
IDS_BOWL = [1, 512, 29901, 1724, 3158, 881, 278, 19964, 2125, 304, 5839, 701, 278,
            4628, 12580, 29880, 1546, 278, 15284, 322, 278, 364, 420, 9089, 322,
            2058, 372, 373, 278, 15284, 29973, 13, 3744, 29901, 29871]
IDS_SOUP = [1, 512, 29901, 1724, 3158, 881, 278, 19964, 2125, 304, 1925, 1716, 278,
            22968, 22300, 322, 278, 6454, 1219, 12507, 346, 297, 278, 25972, 29973,
            13, 3744, 29901, 29871]
# Spliced from IDS_BOWL: "...take to" + "pick up the black bowl" + "?\nOut:" + 29871
# (the reference tokenizer confirms it).
IDS_BOWL_SHORT = IDS_BOWL[:16] + IDS_BOWL[-5:]

# The reference tokenizer: transformers' LlamaTokenizerFast (as OpenVLA's
# processor) on Llama-2's tokenizer.json, vendored in the repository with its
# provenance (tests/data/llama2/PROVENANCE.md).  Data, not project code.
DEFAULT_TOKENIZER = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "data",
                                 "llama2", "tokenizer.json.gz")
PAD_TOKEN = "<PAD>"  # added token 32000 of openvla-7b's tokenizer (§5)

# Synthetic dataset statistics (§7.3 format).  "bridge_orig" has the EEF_POS
# mask (gripper not normalised); "fractal20220817_data" is deliberately all-true
# so that both branches of the un-normalisation are exercised.
def _stats(q01, q99, mask, mean, std, mn, mx, n_tr, n_traj):
    return OrderedDict([
        ("action", OrderedDict([("mean", mean), ("std", std), ("max", mx), ("min", mn),
                                ("q01", q01), ("q99", q99), ("mask", mask)])),
        ("proprio", OrderedDict([("mean", [0.0] * 7), ("std", [0.0] * 7),
                                 ("max", [0.0] * 7), ("min", [0.0] * 7),
                                 ("q01", [0.0] * 7), ("q99", [0.0] * 7)])),
        ("num_transitions", n_tr),
        ("num_trajectories", n_traj),
    ])


NORM_STATS = OrderedDict([
    ("bridge_orig", _stats(
        q01=[-0.02872725, -0.04170349, -0.02609182, -0.08092105, -0.09288965, -0.20718276, 0.0],
        q99=[0.02830267, 0.04085525, 0.04016159, 0.08192048, 0.07792851, 0.20382574, 1.0],
        mask=[True, True, True, True, True, True, False],
        mean=[0.00023341, 0.00013004, -0.00012762, -0.00015565, -0.00040393, 0.00023557, 0.57679681],
        std=[0.00976558, 0.01368986, 0.01266250, 0.02853446, 0.03063795, 0.07691275, 0.49715912],
        mn=[-0.40098253, -0.30475938, -0.38147852, -0.81239420, -0.97389424, -1.45079410, 0.0],
        mx=[0.41691166, 0.25864795, 0.21218234, 3.12220430, 1.86181544, 6.27832031, 1.0],
        n_tr=2135463, n_traj=60064)),
    ("fractal20220817_data", _stats(
        q01=[-0.22453527, -0.14820013, -0.23158756, -0.35179458, -0.41930750, -0.43643770, 0.0],
        q99=[0.17824687, 0.14938401, 0.21842158, 0.58969968, 0.35272333, 0.44796537, 1.0],
        mask=[True] * 7,
        mean=[0.00696389, 0.00627008, -0.01263256, 0.04330839, -0.00570499, 0.00089247, 0.53784722],
        std=[0.06925472, 0.06019009, 0.07354742, 0.15605888, 0.13164656, 0.14593062, 0.49522898],
        mn=[-2.02045202, -5.49789953, -2.03166342, -1.56869912, -1.54231238, -2.31000000, 0.0],
        mx=[2.99845934, 22.09121323, 2.75256538, 1.57078660, 1.53084362, 1.57071173, 1.0],
        n_tr=3786400, n_traj=87212)),
])

# Golden cases.  image = (width, height, style).  Case 2 is NOT 224x224 and
# therefore exercises the PIL bicubic resize (§1.1 step 2).  The ids of every
# case come from the reference tokenizer on the prompt of the lower-cased
# instruction (§5: the harness lower-cases, Python's str.lower); spec_ids, where
# given, must equal them.  Case 4 exercises the tokenizer: capitals (lower-cased
# by the prompt), punctuation, digits (split one by one in Llama-2), and the
# non-ASCII "°" and "ë" (already lower case: the engine lower-cases ASCII only).
CASES = [
    dict(instruction="pick up the black bowl between the plate and the ramekin and place it on the plate",
         spec_ids=IDS_BOWL, spec_source="spec §5 test vector 1 (Llama-2 tokenizer, transformers 4.40.1)",
         unnorm_key="bridge_orig", image=(224, 224, 0)),
    dict(instruction="put both the alphabet soup and the tomato sauce in the basket",
         spec_ids=IDS_SOUP, spec_source="spec §5 test vector 2 (OFT C++ test)",
         unnorm_key="fractal20220817_data", image=(224, 224, 1)),
    dict(instruction="pick up the black bowl between the plate and the ramekin and place it on the plate",
         spec_ids=IDS_BOWL, spec_source="spec §5 test vector 1 (Llama-2 tokenizer, transformers 4.40.1)",
         unnorm_key="fractal20220817_data", image=(256, 192, 2)),
    dict(instruction="pick up the black bowl",
         spec_ids=IDS_BOWL_SHORT, spec_source="spliced from spec §5 vector 1 (ids[:16] + ids[-5:])",
         unnorm_key="bridge_orig", image=(224, 224, 3)),
    dict(instruction="Rotate the RED knob 90\u00b0 to the left, then put 2 cups on Zo\u00eb's tray!",
         unnorm_key="bridge_orig", image=(224, 224, 4)),
]

# Batched cases: these single cases go through ONE batched forward (both
# towers, the projector, one prefill of both prompts, batched decode steps) and
# each item must equal its single-case files (the reference checks that itself;
# the C++ test checks the engine's batch against the single-case files).
# Case 4 and case 2 differ in image (and its size), prompt length and unnorm key.
BATCHES = [[4, 2]]

TOPK = 16  # top-k logits stored per generated step


# ============================================================================
# Pure helpers (numpy only)
# ============================================================================

def round_to_bf16(x: np.ndarray) -> np.ndarray:
    """Round float32 values to the nearest bf16 (round-to-nearest-even), returned
    as float32 holding exactly those bf16 values.  No NaN/Inf handling needed."""
    x = np.ascontiguousarray(x, dtype=np.float32)
    u = x.view(np.uint32).astype(np.uint64)
    r = (u + 0x7FFF + ((u >> 16) & 1)) >> 16
    out = (r.astype(np.uint32) << 16).view(np.float32)
    return out.reshape(x.shape)


def bf16_bytes(x: np.ndarray) -> bytes:
    """Little-endian BF16 bytes of a float32 array whose values are already
    exactly bf16-representable (asserted)."""
    x = np.ascontiguousarray(x, dtype=np.float32)
    u = x.view(np.uint32)
    if np.any(u & 0xFFFF):
        raise ValueError("bf16_bytes: value not exactly representable in bf16")
    return (u >> 16).astype("<u2").tobytes()


_ST_DTYPES = {  # safetensors dtype -> (numpy little-endian dtype, itemsize)
    "F32": ("<f4", 4), "F64": ("<f8", 8), "I64": ("<i8", 8), "U8": ("|u1", 1),
    "BF16": (None, 2), "I32": ("<i4", 4),
}


def safetensors_bytes(tensors, metadata=None) -> bytes:
    """Serialise tensors to the safetensors format by hand.

    tensors: list of (name, dtype_str, np.ndarray).  For "BF16" the array must be
    float32 holding bf16-exact values.  Layout: u64-LE header length, JSON
    header (padded with spaces to a multiple of 8), then the raw tensor bytes,
    contiguous, in the given order.
    """
    header = OrderedDict()
    if metadata:
        md = OrderedDict()
        for k, v in metadata.items():
            if not isinstance(k, str) or not isinstance(v, str):
                raise TypeError(f"__metadata__ must be str->str, got {k!r}: {type(v)}")
            md[k] = v
        header["__metadata__"] = md
    blobs = []
    off = 0
    seen = set()
    for name, dt, arr in tensors:
        if name in seen:
            raise ValueError(f"duplicate tensor name {name}")
        seen.add(name)
        if dt not in _ST_DTYPES:
            raise ValueError(f"unsupported dtype {dt}")
        arr = np.asarray(arr)
        if dt == "BF16":
            b = bf16_bytes(arr)
        else:
            npdt, _ = _ST_DTYPES[dt]
            b = np.ascontiguousarray(arr.astype(npdt, copy=False)).tobytes()
        n_el = int(np.prod(arr.shape)) if arr.ndim else 1
        assert len(b) == n_el * _ST_DTYPES[dt][1], (name, len(b), n_el)
        header[name] = OrderedDict([("dtype", dt), ("shape", [int(s) for s in arr.shape]),
                                    ("data_offsets", [off, off + len(b)])])
        off += len(b)
        blobs.append(b)
    hjson = json.dumps(header, separators=(",", ":")).encode("utf-8")
    pad = (-(8 + len(hjson))) % 8
    hjson += b" " * pad
    return struct.pack("<Q", len(hjson)) + hjson + b"".join(blobs)


def parse_safetensors(buf: bytes):
    """Minimal reader (for self-checks): returns (metadata, {name: (dtype, shape, bytes)})."""
    (hlen,) = struct.unpack("<Q", buf[:8])
    header = json.loads(buf[8:8 + hlen].decode("utf-8"))
    meta = header.pop("__metadata__", {})
    data = buf[8 + hlen:]
    out = OrderedDict()
    end = 0
    for name, info in sorted(header.items(), key=lambda kv: kv[1]["data_offsets"][0]):
        a, b = info["data_offsets"]
        assert a == end, f"non-contiguous data at {name}"
        end = b
        out[name] = (info["dtype"], info["shape"], data[a:b])
    assert end == len(data), "trailing bytes in safetensors data section"
    return meta, out


def st_array(dtype: str, shape, raw: bytes) -> np.ndarray:
    """Decode one tensor returned by parse_safetensors to numpy (BF16 -> float32)."""
    if dtype == "BF16":
        u = np.frombuffer(raw, dtype="<u2").astype(np.uint32) << 16
        return u.view(np.float32).reshape(shape)
    return np.frombuffer(raw, dtype=_ST_DTYPES[dtype][0]).reshape(shape)


def write_gzip(path: str, data: bytes, level: int = 9) -> None:
    """Deterministic gzip (no file name, mtime 0, level 9 unless told)."""
    with open(path, "wb") as f:
        with gzip.GzipFile(filename="", mode="wb", fileobj=f, compresslevel=level, mtime=0) as gz:
            gz.write(data)


def sha256_file(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def make_image(width: int, height: int, style: int, seed: int) -> np.ndarray:
    """Deterministic synthetic RGB uint8 image [H, W, 3]: smooth gradients,
    coloured rectangles/discs and small integer noise (compressible, not flat)."""
    rng = np.random.default_rng([seed, 7919, style])
    yy, xx = np.meshgrid(np.arange(height, dtype=np.float64) / max(height - 1, 1),
                         np.arange(width, dtype=np.float64) / max(width - 1, 1), indexing="ij")
    img = np.zeros((height, width, 3), dtype=np.float64)
    if style == 0:
        img[..., 0] = 40 + 160 * xx
        img[..., 1] = 60 + 120 * yy
        img[..., 2] = 200 - 150 * xx * yy
    elif style == 1:
        d = (xx + yy) / 2
        img[..., 0] = 230 - 180 * d
        img[..., 1] = 90 + 100 * np.sin(3.0 * math.pi * d) ** 2
        img[..., 2] = 30 + 200 * d
    elif style == 2:
        img[..., 0] = 128 + 100 * np.cos(6.0 * math.pi * xx)
        img[..., 1] = 50 + 180 * yy
        img[..., 2] = 128 + 90 * np.sin(4.0 * math.pi * yy + 2.0 * xx)
    elif style == 4:
        ring = np.hypot(xx - 0.4, yy - 0.6)
        img[..., 0] = 120 + 100 * np.cos(9.0 * math.pi * ring)
        img[..., 1] = 40 + 150 * (1.0 - yy)
        img[..., 2] = 60 + 140 * ((np.floor(xx * 5) % 2) * 0.5 + 0.5 * xx)
    else:
        checker = ((np.floor(xx * 7) + np.floor(yy * 7)) % 2)
        img[..., 0] = 70 + 120 * checker + 40 * yy
        img[..., 1] = 200 - 130 * xx
        img[..., 2] = 90 + 60 * checker * xx
    # rectangles
    for _ in range(5):
        w = int(rng.integers(width // 8, width // 3))
        h = int(rng.integers(height // 8, height // 3))
        x0 = int(rng.integers(0, width - w))
        y0 = int(rng.integers(0, height - h))
        img[y0:y0 + h, x0:x0 + w, :] = rng.integers(0, 256, 3)
    # discs
    for _ in range(3):
        cx, cy = rng.uniform(0.1, 0.9) * width, rng.uniform(0.1, 0.9) * height
        r = rng.uniform(0.05, 0.15) * min(width, height)
        m = (xx * (width - 1) - cx) ** 2 + (yy * (height - 1) - cy) ** 2 < r * r
        img[m] = rng.integers(0, 256, 3)
    # light integer noise in one horizontal band only (keeps the files small
    # while the band still exercises every code path with non-smooth data)
    y0, y1 = height // 3, height // 3 + max(height // 8, 1)
    img[y0:y1] += rng.integers(-2, 3, size=img[y0:y1].shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def decode_actions(token_ids, norm_stats_entry, vocab_size_full=LLM["vocab_size"],
                   pad_to_multiple_of=PAD_TO_MULTIPLE_OF, n_bins=N_ACTION_BINS):
    """§6.2-§6.3 action decoding in float64.  Returns (a_norm, a)."""
    vocab = vocab_size_full - pad_to_multiple_of          # 32000
    bins = np.linspace(-1.0, 1.0, n_bins)
    centers = (bins[:-1] + bins[1:]) / 2.0                 # 255 centres
    ids = np.asarray(token_ids, dtype=np.int64)
    k = np.clip(vocab - ids - 1, 0, centers.shape[0] - 1)
    a_norm = centers[k]
    st = norm_stats_entry["action"]
    mask = np.asarray(st.get("mask", [True] * len(st["q01"])), dtype=bool)
    lo = np.asarray(st["q01"], dtype=np.float64)
    hi = np.asarray(st["q99"], dtype=np.float64)
    a = np.where(mask, 0.5 * (a_norm + 1.0) * (hi - lo) + lo, a_norm)
    return a_norm.astype(np.float64), a.astype(np.float64)


def name_pattern(name: str) -> str:
    """Replace block/layer indices by {i} (used to compare tiny vs full names)."""
    return re.sub(r"\.(blocks|layers)\.\d+\.", r".\1.{i}.", name)


def openvla_name(prefix_kind: str, key: str) -> str:
    """Map a timm / projector / HF key to its openvla-7b checkpoint name (§7.2, §11.3)."""
    if prefix_kind == "dino":
        key = re.sub(r"\.ls([12])\.gamma$", r".ls\1.scale_factor", key)
        return "vision_backbone.featurizer." + key
    if prefix_kind == "siglip":
        key = re.sub(r"\.ls([12])\.gamma$", r".ls\1.scale_factor", key)  # (none expected)
        return "vision_backbone.fused_featurizer." + key
    if prefix_kind == "projector":
        return "projector." + key
    if prefix_kind == "llm":
        return "language_model." + key
    raise ValueError(prefix_kind)


def _stable_seed(seed: int, name: str):
    return [seed, zlib.crc32(name.encode("utf-8"))]


def round_significand(x: np.ndarray, bits: int) -> np.ndarray:
    """Round float values to `bits` significant bits (leading one included,
    ties to even), returned as float32; exact in bf16 for bits <= 8."""
    m, e = np.frexp(np.asarray(x, dtype=np.float64))        # x = m * 2**e, 0.5 <= |m| < 1
    return np.ldexp(np.round(m * 2.0 ** bits) / 2.0 ** bits, e).astype(np.float32)


# Significant bits of the random weights (embed_tokens / lm_head aside): bf16
# holds 8; 3 (values +-{1, 1.25, 1.5, 1.75} * 2^e) still make a wrong tensor,
# transpose, bias or scale plainly visible, and the gzipped checkpoint shrinks
# by 40% (the golden data must stay within 5 MB in the repository).  The
# engine computes with them exactly as with any other bf16 values.
WEIGHT_SIGNIFICANT_BITS = 3


def random_param(name: str, shape, seed: int) -> np.ndarray:
    """Re-randomisation rule of §11.4 keyed on the *openvla* tensor name.
    Returns float32 values that are exactly bf16-representable."""
    rng = np.random.default_rng(_stable_seed(seed, name))
    shape = tuple(int(s) for s in shape)
    leaf = name.rsplit(".", 1)[-1]
    mod = name.rsplit(".", 2)[-2] if name.count(".") >= 2 else ""

    if name.endswith("embed_tokens.weight") or name.endswith("lm_head.weight"):
        # Random signs: +-c (c = 1 for embed_tokens, 1/8 for lm_head).  Two
        # levels compress to ~1.4 bits a value (the two [32064, 64] matrices
        # are most of the checkpoint); rows still differ from each other with
        # overwhelming probability, so a wrong row or a tied head is visible.
        c = 1.0 if "embed_tokens" in name else 0.125
        v = c * (2.0 * rng.integers(0, 2, size=shape) - 1.0)
        if name.endswith("lm_head.weight"):
            # Make the 256 action-token rows (ids 31744..31999) 1.5x larger so that
            # greedy decoding lands in the action range part of the time and the
            # bin decode (§6.2) gets real work; values stay exact in bf16.
            v[31744:32000] *= 1.5
        return v.astype(np.float32)

    if leaf == "scale_factor" or leaf == "gamma":            # LayerScale
        v = rng.uniform(0.6, 1.4, size=shape)
    elif ("norm" in mod or "layernorm" in mod) and leaf == "weight":   # LN / RMSNorm weight
        v = rng.uniform(0.7, 1.3, size=shape)
    elif leaf == "bias":
        v = 0.05 * rng.standard_normal(shape)
    elif leaf in ("cls_token", "reg_token", "latent"):
        v = rng.standard_normal(shape)
    elif leaf == "pos_embed":
        v = 0.5 * rng.standard_normal(shape)
    elif leaf == "weight" and len(shape) == 4:                 # patch-embed conv
        fan_in = shape[1] * shape[2] * shape[3]
        v = rng.standard_normal(shape) / math.sqrt(fan_in)
    elif leaf == "weight" and len(shape) == 2:                 # Linear [out, in]
        v = rng.standard_normal(shape) / math.sqrt(shape[1])
    else:
        raise ValueError(f"random_param: no rule for tensor {name} {shape}")
    out = round_significand(v, WEIGHT_SIGNIFICANT_BITS)
    assert np.array_equal(round_to_bf16(out), out)
    return out


# ============================================================================
# torch part
# ============================================================================

def _import_stack():
    import torch  # noqa: F401
    import timm  # noqa: F401
    import transformers  # noqa: F401
    return sys.modules["torch"], sys.modules["timm"], sys.modules["transformers"]


def _versions():
    import platform
    v = OrderedDict(python=platform.python_version(), numpy=np.__version__)
    for mod in ("torch", "timm", "transformers", "tokenizers", "safetensors", "accelerate", "PIL"):
        try:
            m = __import__(mod)
            v[mod] = getattr(m, "__version__", "?")
        except Exception as e:  # pragma: no cover
            v[mod] = f"missing ({e.__class__.__name__})"
    v["zlib"] = zlib.ZLIB_RUNTIME_VERSION          # the gzip bytes depend on it
    # On Debian, the packages behind torch's numerics (a security update keeps
    # torch.__version__ but may change the bits): recorded so that a byte
    # difference with "the same versions" really means the same stack.
    import shutil
    import subprocess
    if shutil.which("dpkg-query"):
        pkgs = ("python3-torch", "python3-numpy", "python3-pil", "libopenblas0-pthread",
                "libdnnl2", "libsleef3", "zlib1g")
        try:
            out = subprocess.run(["dpkg-query", "-W", "-f=${Package} ${Version}\\n", *pkgs],
                                 capture_output=True, text=True, timeout=60).stdout
        except (OSError, subprocess.SubprocessError):  # pragma: no cover
            out = ""
        for line in out.splitlines():
            name, _, ver = line.partition(" ")
            if ver:
                v[f"deb:{name}"] = ver
    return v


def _maxdiff(a, b):
    import torch
    a = a.detach().to(torch.float64)
    b = b.detach().to(torch.float64)
    assert a.shape == b.shape, (tuple(a.shape), tuple(b.shape))
    return float((a - b).abs().max()), float(max(a.abs().max(), b.abs().max(), 1.0))


def assert_close(what, a, b, rtol=1e-4):
    d, s = _maxdiff(a, b)
    ok = d <= rtol * s
    print(f"    check {what:<48s} max|diff|={d:.3e} (scale {s:.3g}) {'OK' if ok else 'FAIL'}")
    if not ok:
        raise AssertionError(f"{what}: max|diff| {d} > {rtol} * {s}")


def assert_exact(what, a, b):
    import torch
    ok = a.shape == b.shape and torch.equal(a, b)
    print(f"    check {what:<48s} {'bit-exact OK' if ok else 'FAIL'}")
    if not ok:
        d, s = _maxdiff(a, b)
        raise AssertionError(f"{what}: not bit-exact (max|diff| {d})")


# ---------------------------------------------------------------- vision ----

def build_tower(timm, torch, which: str, tiny: bool):
    """Create a timm VisionTransformer configured like the openvla-7b tower.

    The registered openvla model name is used with size overrides (same code
    path as OpenVLA: pretrained=False, num_classes=0, img_size=224,
    act_layer=None); if that fails, an equivalent VisionTransformer is built
    directly."""
    real_id = DINO_TIMM_ID if which == "dino" else SIGLIP_TIMM_ID
    base = dict(pretrained=False, num_classes=0, img_size=IMG, act_layer=None)
    if which == "dino":
        full = dict(patch_size=PATCH, embed_dim=1024, depth=24, num_heads=16, mlp_ratio=4.0,
                    init_values=1e-5, reg_tokens=4, no_embed_class=True, class_token=True)
        small = dict(embed_dim=DINO["embed_dim"], depth=DINO["depth"], num_heads=DINO["num_heads"],
                     mlp_ratio=DINO["mlp_hidden"] / DINO["embed_dim"])
    else:
        full = dict(patch_size=PATCH, embed_dim=1152, depth=27, num_heads=16, mlp_ratio=3.7362,
                    class_token=False, global_pool="map")
        small = dict(embed_dim=SIGLIP["embed_dim"], depth=SIGLIP["depth"],
                     num_heads=SIGLIP["num_heads"],
                     mlp_ratio=SIGLIP["mlp_hidden"] / SIGLIP["embed_dim"])
    over = small if tiny else {}
    try:
        model = timm.create_model(real_id, **base, **over)
        how = f"timm.create_model({real_id!r}, {over})"
    except Exception as e:
        print(f"  [warn] timm.create_model({real_id!r}) failed ({e!r}); "
              f"falling back to VisionTransformer(...)")
        from timm.models.vision_transformer import VisionTransformer
        cfg = dict(full, **over)
        model = VisionTransformer(img_size=IMG, num_classes=0, act_layer=None, **cfg)
        how = f"VisionTransformer({cfg})"
    return model, how


def check_tower_structure(torch, m, which: str, cfg: dict):
    """Assert that the timm model really has the openvla tower structure."""
    nn = torch.nn
    D = cfg["embed_dim"]
    assert len(m.blocks) == cfg["depth"], (which, len(m.blocks))
    assert m.patch_embed.proj.weight.shape == (D, 3, PATCH, PATCH)
    assert m.patch_embed.proj.bias is not None, "patch embed must have a bias (pre_norm=False)"
    assert tuple(m.pos_embed.shape) == (1, NUM_PATCHES, D), tuple(m.pos_embed.shape)
    assert isinstance(m.norm_pre, nn.Identity)
    assert not getattr(m, "dynamic_img_size", False)
    npt = (1 if cfg["class_token"] else 0) + cfg["num_registers"]
    assert m.num_prefix_tokens == npt, (which, m.num_prefix_tokens)
    assert (m.cls_token is not None) == cfg["class_token"]
    reg = getattr(m, "reg_token", None)
    if cfg["num_registers"]:
        assert reg is not None and tuple(reg.shape) == (1, cfg["num_registers"], D)
        assert getattr(m, "no_embed_class", False), "DINOv2 pos_embed must cover patches only"
    else:
        assert reg is None
    if which == "siglip":
        assert getattr(m, "attn_pool", None) is not None, "SigLIP must have global_pool='map'"
    assert isinstance(m.head, nn.Identity)
    for i, b in enumerate(m.blocks):
        assert b.attn.num_heads == cfg["num_heads"]
        assert b.attn.qkv.bias is not None, "qkv_bias must be True"
        assert isinstance(getattr(b.attn, "q_norm", nn.Identity()), nn.Identity)
        assert isinstance(getattr(b.attn, "k_norm", nn.Identity()), nn.Identity)
        assert b.mlp.fc1.out_features == cfg["mlp_hidden"], (which, b.mlp.fc1.out_features)
        assert isinstance(getattr(b.mlp, "norm", nn.Identity()), nn.Identity)
        for ls in (b.ls1, b.ls2):
            assert isinstance(ls, nn.Identity) != cfg["layer_scale"], (which, type(ls))
        for ln in (b.norm1, b.norm2):
            assert isinstance(ln, nn.LayerNorm) and abs(ln.eps - 1e-6) < 1e-12, (which, ln)
        # exact-erf GELU (numerical check, independent of the class used)
        x = torch.linspace(-4, 4, 101)
        ref = 0.5 * x * (1.0 + torch.erf(x / math.sqrt(2.0)))
        assert torch.allclose(b.mlp.act(x), ref, atol=1e-6), f"{which} block {i}: act is not erf GELU"
    assert isinstance(m.norm, nn.LayerNorm) and abs(m.norm.eps - 1e-6) < 1e-12


def vit_manual(torch, m, x, cfg):
    """Independent re-implementation of the tower math (§2.1-§2.3) using only
    the parameters.  Returns the taken block output without prefix tokens."""
    F = torch.nn.functional
    D, H = cfg["embed_dim"], cfg["num_heads"]
    hd = D // H
    B = x.shape[0]
    t = F.conv2d(x, m.patch_embed.proj.weight, m.patch_embed.proj.bias, stride=PATCH)
    t = t.flatten(2).transpose(1, 2)                        # [B, 256, D], row-major patches
    t = t + m.pos_embed                                      # patches only
    pre = []
    if cfg["class_token"]:
        pre.append(m.cls_token.expand(B, -1, -1))
    if cfg["num_registers"]:
        pre.append(m.reg_token.expand(B, -1, -1))
    t = torch.cat(pre + [t], dim=1)
    for i in range(cfg["taken_block"] + 1):
        b = m.blocks[i]
        h = F.layer_norm(t, (D,), b.norm1.weight, b.norm1.bias, 1e-6)
        qkv = h @ b.attn.qkv.weight.T + b.attn.qkv.bias
        q, k, v = qkv.reshape(B, -1, 3, H, hd).permute(2, 0, 3, 1, 4)
        a = torch.softmax((q @ k.transpose(-1, -2)) * hd ** -0.5, dim=-1) @ v
        a = a.transpose(1, 2).reshape(B, -1, D) @ b.attn.proj.weight.T + b.attn.proj.bias
        if cfg["layer_scale"]:
            a = a * b.ls1.gamma
        t = t + a
        h = F.layer_norm(t, (D,), b.norm2.weight, b.norm2.bias, 1e-6)
        h = h @ b.mlp.fc1.weight.T + b.mlp.fc1.bias
        h = 0.5 * h * (1.0 + torch.erf(h / math.sqrt(2.0)))
        h = h @ b.mlp.fc2.weight.T + b.mlp.fc2.bias
        if cfg["layer_scale"]:
            h = h * b.ls2.gamma
        t = t + h
    npt = (1 if cfg["class_token"] else 0) + cfg["num_registers"]
    return t[:, npt:]


def tower_features(torch, m, x, cfg, which):
    """Features as OpenVLA takes them: get_intermediate_layers(n={depth-2}),
    prefix dropped, no final norm.  Cross-checked two ways."""
    k = cfg["taken_block"]
    out = m.get_intermediate_layers(x, n=[k], reshape=False, return_prefix_tokens=False, norm=False)
    assert isinstance(out, (list, tuple)) and len(out) == 1, type(out)
    feat = out[0]
    assert tuple(feat.shape) == (x.shape[0], NUM_PATCHES, cfg["embed_dim"]), tuple(feat.shape)
    # (a) chain of timm's own sub-modules
    t = m.patch_embed(x)
    t = m._pos_embed(t)
    t = m.norm_pre(t)
    for i in range(k + 1):
        t = m.blocks[i](t)
    assert_exact(f"{which}: get_intermediate_layers == blocks[0..{k}]", feat, t[:, m.num_prefix_tokens:])
    # (b) fully independent math
    assert_close(f"{which}: timm == independent ViT math", feat, vit_manual(torch, m, x, cfg))
    return feat


# -------------------------------------------------------------- projector ---

def make_projector_class(torch):
    nn = torch.nn

    class FusedGeluMLPProjector(nn.Module):
        """no-align+fused-gelu-mlp (§3): fc1 -> GELU -> fc2 -> GELU -> fc3."""

        def __init__(self, fused_dim, llm_dim):
            super().__init__()
            self.fc1 = nn.Linear(fused_dim, 4 * fused_dim, bias=True)
            self.fc2 = nn.Linear(4 * fused_dim, llm_dim, bias=True)
            self.fc3 = nn.Linear(llm_dim, llm_dim, bias=True)
            self.act_fn1 = nn.GELU()     # exact erf
            self.act_fn2 = nn.GELU()

        def forward(self, x):
            return self.fc3(self.act_fn2(self.fc2(self.act_fn1(self.fc1(x)))))

    return FusedGeluMLPProjector


# -------------------------------------------------------------------- LLM ---

def make_llama_config(transformers, full: bool):
    """LlamaConfig for the tiny model (all fields explicit) or the 7B default
    (defaults + vocab 32064 / pad 32000, exactly as the openvla export, §4.1)."""
    LlamaConfig = transformers.LlamaConfig
    if full:
        cfg = LlamaConfig(vocab_size=32064, pad_token_id=32000)
    else:
        kw = {k: v for k, v in LLM.items() if k not in ("rope_theta", "head_dim")}
        defaults = LlamaConfig()
        if hasattr(defaults, "rope_parameters"):      # transformers >= 5
            kw["rope_parameters"] = {"rope_type": "default", "rope_theta": LLM["rope_theta"]}
        else:                                          # transformers 4.x
            kw["rope_theta"] = LLM["rope_theta"]
        if "head_dim" in LlamaConfig().to_dict():
            kw["head_dim"] = LLM["head_dim"]
        cfg = LlamaConfig(**kw)
    # Eager attention in fp32 (version-robust way of asking for it)
    for setter in (lambda: setattr(cfg, "_attn_implementation", "eager"),
                   lambda: setattr(cfg, "attn_implementation", "eager")):
        try:
            setter()
            break
        except Exception:
            pass
    return cfg


def llama_rope_theta(cfg):
    rp = getattr(cfg, "rope_parameters", None)
    if isinstance(rp, dict) and "rope_theta" in rp:
        return float(rp["rope_theta"])
    return float(getattr(cfg, "rope_theta"))


def llama_manual(torch, model, embeds):
    """Independent Llama forward (§4.1) over a full sequence, no cache.
    Returns (list of decoder-layer outputs, final-normed hidden, logits)."""
    c = model.config
    Hq, Hk = c.num_attention_heads, c.num_key_value_heads
    d = c.hidden_size
    hd = getattr(c, "head_dim", None) or d // Hq
    eps = c.rms_norm_eps
    theta = llama_rope_theta(c)

    def rms(x, w):
        return x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + eps) * w

    N = embeds.shape[1]
    pos = torch.arange(N, dtype=torch.float32)
    inv = 1.0 / (theta ** (torch.arange(0, hd, 2, dtype=torch.float32) / hd))
    fr = pos[:, None] * inv[None, :]
    emb = torch.cat([fr, fr], dim=-1)
    cos, sin = emb.cos(), emb.sin()

    def rot(x):  # rotate_half (NeoX layout)
        return torch.cat([-x[..., hd // 2:], x[..., :hd // 2]], dim=-1)

    mask = torch.full((N, N), float("-inf")).triu(1)
    h = embeds
    outs = []
    for L in model.model.layers:
        x = rms(h, L.input_layernorm.weight)
        q = (x @ L.self_attn.q_proj.weight.T).view(1, N, Hq, hd).transpose(1, 2)
        k = (x @ L.self_attn.k_proj.weight.T).view(1, N, Hk, hd).transpose(1, 2)
        v = (x @ L.self_attn.v_proj.weight.T).view(1, N, Hk, hd).transpose(1, 2)
        q = q * cos + rot(q) * sin
        k = k * cos + rot(k) * sin
        rep = Hq // Hk
        k = k.repeat_interleave(rep, dim=1)
        v = v.repeat_interleave(rep, dim=1)
        a = torch.softmax(q @ k.transpose(-1, -2) * hd ** -0.5 + mask, dim=-1) @ v
        a = a.transpose(1, 2).reshape(1, N, Hq * hd) @ L.self_attn.o_proj.weight.T
        h = h + a
        x = rms(h, L.post_attention_layernorm.weight)
        g = x @ L.mlp.gate_proj.weight.T
        u = x @ L.mlp.up_proj.weight.T
        h = h + (torch.nn.functional.silu(g) * u) @ L.mlp.down_proj.weight.T
        outs.append(h)
    hn = rms(h, model.model.norm.weight)
    return outs, hn, hn @ model.lm_head.weight.T


def greedy_id(logits_1d):
    """argmax, lowest id on ties (§6.1)."""
    import torch
    m = logits_1d.max()
    return int(torch.nonzero(logits_1d == m)[0, 0])


# ------------------------------------------------------------ preprocess ----

def preprocess(torch, img_u8: np.ndarray):
    """§1.1/§1.2 in float32: PIL bicubic resize to 224x224, /255, DINO and SigLIP
    normalisation, channel stack (DINO first).  No bf16 rounding."""
    from PIL import Image
    resample = getattr(Image, "Resampling", Image).BICUBIC
    assert img_u8.ndim == 3 and img_u8.shape[2] == 3 and img_u8.dtype == np.uint8
    pil = Image.fromarray(np.ascontiguousarray(img_u8)).convert("RGB")
    res = pil.resize((IMG, IMG), resample)
    arr = np.asarray(res, dtype=np.uint8).copy()
    assert arr.shape == (IMG, IMG, 3)
    if img_u8.shape[:2] == (IMG, IMG):
        assert np.array_equal(arr, img_u8), "PIL resize of a 224x224 image must be the identity"
        resize_note = "identity (input already 224x224)"
    else:
        resize_note = "PIL.Image.resize((224,224), BICUBIC)"
    x = torch.from_numpy(arr).permute(2, 0, 1).contiguous().to(torch.float32).div(255.0)
    dm = torch.tensor(DINO_MEAN, dtype=torch.float32)[:, None, None]
    ds = torch.tensor(DINO_STD, dtype=torch.float32)[:, None, None]
    sm = torch.tensor(SIGLIP_MEAN, dtype=torch.float32)[:, None, None]
    ss = torch.tensor(SIGLIP_STD, dtype=torch.float32)[:, None, None]
    pv = torch.cat([(x - dm) / ds, (x - sm) / ss], dim=0)
    assert pv.shape == (6, IMG, IMG) and pv.dtype == torch.float32
    # pixel_values is an elementwise function of the resized uint8 image: the
    # same ops on the 256 byte values give a [6, 256] table from which
    # pixel_values is rebuilt bit-exactly (stored instead of [6, 224, 224]).
    v = torch.arange(256, dtype=torch.uint8).to(torch.float32).div(255.0)
    lut = torch.stack([(v - dm[c, 0, 0]) / ds[c, 0, 0] for c in range(3)] +
                      [(v - sm[c, 0, 0]) / ss[c, 0, 0] for c in range(3)])
    rebuilt = torch.stack([lut[c][torch.from_numpy(arr[..., c % 3].astype(np.int64))]
                           for c in range(6)])
    assert torch.equal(rebuilt, pv), "pixel_values must be rebuilt bit-exactly from the table"
    return pv, resize_note, arr, lut


# ------------------------------------------------------------- building ----

def randomize_module(torch, module, kind: str, seed: int):
    """Overwrite every parameter with the §11.4 random values (bf16-exact)."""
    with torch.no_grad():
        for key, p in module.named_parameters():
            name = openvla_name(kind, key)
            v = random_param(name, tuple(p.shape), seed)
            p.copy_(torch.from_numpy(v))
            assert torch.equal(p, p.to(torch.bfloat16).to(torch.float32)), name


def collect_state(torch, module, kind: str):
    """(openvla name, fp32 numpy) for every persistent tensor of the module,
    dropping rotary inv_freq buffers."""
    out = []
    dropped = []
    params = {k for k, _ in module.named_parameters()}
    extra = [k for k in module.state_dict() if k not in params
             and "inv_freq" not in k and "rotary_emb" not in k]
    assert not extra, f"persistent non-parameter tensors would not be re-randomised: {extra}"
    for key, t in module.state_dict().items():
        if "inv_freq" in key or "rotary_emb" in key:
            dropped.append(key)
            continue
        if not torch.is_floating_point(t):
            raise AssertionError(f"unexpected non-float tensor {key} {t.dtype}")
        out.append((openvla_name(kind, key), t.detach().to(torch.float32).cpu().numpy().copy()))
    if dropped:
        print(f"  dropped non-checkpoint buffers ({kind}): {dropped}")
    return out


def build_tiny(args):
    torch, timm, transformers = _import_stack()
    torch.manual_seed(args.seed)

    print("== building tiny random OpenVLA ==")
    dino, how_d = build_tower(timm, torch, "dino", tiny=True)
    sigl, how_s = build_tower(timm, torch, "siglip", tiny=True)
    print(f"  DINO   : {how_d}")
    print(f"  SigLIP : {how_s}")
    Projector = make_projector_class(torch)
    proj = Projector(FUSED, LLM["hidden_size"])
    cfg = make_llama_config(transformers, full=False)
    llm = transformers.LlamaForCausalLM(cfg)
    for m in (dino, sigl, proj, llm):
        m.float().eval()
    if hasattr(llm, "set_attn_implementation"):
        try:
            llm.set_attn_implementation("eager")
        except Exception as e:
            print(f"  [info] set_attn_implementation('eager') not applied: {e!r}")
    attn_impl = getattr(llm.config, "_attn_implementation", "?")
    print(f"  Llama attention implementation: {attn_impl}")
    assert attn_impl in ("eager", "sdpa"), attn_impl

    check_tower_structure(torch, dino, "dino", DINO)
    check_tower_structure(torch, sigl, "siglip", SIGLIP)
    c = llm.config
    assert (c.hidden_size, c.intermediate_size, c.num_hidden_layers, c.num_attention_heads,
            c.num_key_value_heads, c.vocab_size) == (64, 172, 3, 2, 2, 32064)
    assert abs(c.rms_norm_eps - 1e-6) < 1e-15 and llama_rope_theta(c) == 10000.0
    assert c.tie_word_embeddings is False or c.tie_word_embeddings == 0
    assert c.hidden_act == "silu"
    assert (getattr(c, "head_dim", None) or 32) == 32

    randomize_module(torch, dino, "dino", args.seed)
    randomize_module(torch, sigl, "siglip", args.seed)
    randomize_module(torch, proj, "projector", args.seed)
    randomize_module(torch, llm, "llm", args.seed)
    assert llm.lm_head.weight.data_ptr() != llm.model.embed_tokens.weight.data_ptr()

    # HF rotary table must match theta = 10000 over the full head_dim
    re_ = getattr(llm.model, "rotary_emb", None)
    if re_ is not None and hasattr(re_, "inv_freq"):
        exp = 1.0 / (10000.0 ** (torch.arange(0, 32, 2, dtype=torch.float32) / 32))
        assert_close("llama rotary inv_freq", re_.inv_freq.float(), exp, rtol=1e-6)
    return dict(torch=torch, timm=timm, transformers=transformers,
                dino=dino, sigl=sigl, proj=proj, llm=llm)


# -------------------------------------------------------- checkpoint I/O ----

def write_checkpoint(M, out_dir):
    torch = M["torch"]
    tensors = []
    for kind, mod in (("dino", M["dino"]), ("siglip", M["sigl"]),
                      ("projector", M["proj"]), ("llm", M["llm"])):
        tensors += collect_state(torch, mod, kind)
    names = [n for n, _ in tensors]
    assert len(set(names)) == len(names)
    for bad in ("head.", "fc_norm."):
        for n in names:
            if n.startswith("vision_backbone.") and n.split("featurizer.", 1)[1].startswith(bad):
                raise AssertionError(f"unexpected classifier tensor {n}")
    required = [
        "vision_backbone.featurizer.cls_token", "vision_backbone.featurizer.reg_token",
        "vision_backbone.featurizer.pos_embed", "vision_backbone.featurizer.norm.weight",
        "vision_backbone.featurizer.blocks.0.ls1.scale_factor",
        "vision_backbone.featurizer.blocks.%d.ls2.scale_factor" % (DINO["depth"] - 1),
        "vision_backbone.fused_featurizer.pos_embed", "vision_backbone.fused_featurizer.norm.bias",
        "vision_backbone.fused_featurizer.attn_pool.latent",
        "vision_backbone.fused_featurizer.blocks.%d.mlp.fc2.weight" % (SIGLIP["depth"] - 1),
        "projector.fc1.weight", "projector.fc3.bias",
        "language_model.model.embed_tokens.weight", "language_model.model.norm.weight",
        "language_model.lm_head.weight",
        "language_model.model.layers.%d.mlp.down_proj.weight" % (LLM["num_hidden_layers"] - 1),
    ]
    for r in required:
        assert r in names, f"missing required tensor {r}"
    assert not any(".gamma" in n for n in names)
    assert not any(n.startswith("vision_backbone.fused_featurizer.") and
                   (".ls1." in n or ".ls2." in n or "cls_token" in n or "reg_token" in n) for n in names)

    print(f"== checkpoint tensors ({len(tensors)}) ==")
    total = 0
    for n, a in tensors:
        total += a.size
        print(f"  {n:<72s} {list(a.shape)}")
    print(f"  total parameters (tiny): {total:,}")

    raw = safetensors_bytes([(n, "BF16", a) for n, a in tensors], {"format": "pt"})
    st_path = os.path.join(out_dir, "model.safetensors")
    with open(st_path, "wb") as f:
        f.write(raw)
    # self-check with our reader and (if available) the safetensors library
    _, parsed = parse_safetensors(raw)
    for n, a in tensors:
        dt, shp, b = parsed[n]
        assert dt == "BF16" and list(shp) == list(a.shape)
        assert np.array_equal(st_array(dt, shp, b), a), n
    try:
        from safetensors.torch import load_file
        lib = load_file(st_path)
        for n, a in tensors:
            t = lib[n]
            assert t.dtype == torch.bfloat16, (n, t.dtype)
            assert torch.equal(t.to(torch.float32), torch.from_numpy(a)), n
        print("  safetensors.torch.load_file read-back: OK")
    except ImportError:
        print("  [warn] safetensors not installed: library read-back skipped")
    # level 8: 2% larger than level 9, which spends ~50 s on the two-level matrices
    write_gzip(st_path + ".gz", raw, level=8)
    os.remove(st_path)
    return [n for n, _ in tensors], [list(a.shape) for _, a in tensors], total


def make_config_json(M):
    tc = OrderedDict([
        ("model_type", "llama"), ("architectures", ["LlamaForCausalLM"]),
        ("hidden_size", LLM["hidden_size"]), ("intermediate_size", LLM["intermediate_size"]),
        ("num_hidden_layers", LLM["num_hidden_layers"]),
        ("num_attention_heads", LLM["num_attention_heads"]),
        ("num_key_value_heads", LLM["num_key_value_heads"]), ("head_dim", LLM["head_dim"]),
        ("rms_norm_eps", LLM["rms_norm_eps"]), ("rope_theta", LLM["rope_theta"]),
        ("max_position_embeddings", LLM["max_position_embeddings"]),
        ("vocab_size", LLM["vocab_size"]), ("hidden_act", LLM["hidden_act"]),
        ("attention_bias", False), ("mlp_bias", False),
        ("tie_word_embeddings", False), ("bos_token_id", 1), ("eos_token_id", 2),
        ("pad_token_id", 32000), ("torch_dtype", "bfloat16"),
    ])
    vis = []
    for c in (DINO, SIGLIP):
        vis.append(OrderedDict((k, c[k]) for k in ("embed_dim", "depth", "num_heads", "mlp_hidden",
                                                    "class_token", "num_registers", "layer_scale",
                                                    "taken_block")))
    cfg = OrderedDict([
        ("model_type", "openvla"),
        ("architectures", ["OpenVLAForActionPrediction"]),
        ("auto_map", OrderedDict([
            ("AutoConfig", "configuration_prismatic.OpenVLAConfig"),
            ("AutoModelForVision2Seq", "modeling_prismatic.OpenVLAForActionPrediction")])),
        ("vision_backbone_id", "dinosiglip-vit-so-224px"),
        ("llm_backbone_id", "llama2-7b-pure"),
        ("hf_llm_id", "meta-llama/Llama-2-7b-hf"),
        ("arch_specifier", "no-align+fused-gelu-mlp"),
        ("use_fused_vision_backbone", True),
        ("timm_model_ids", [DINO_TIMM_ID, SIGLIP_TIMM_ID]),
        ("timm_override_act_layers", [None, None]),
        ("image_sizes", [IMG, IMG]),
        ("image_resize_strategy", "resize-naive"),
        ("llm_max_length", 2048),
        ("pad_token_id", 32000),
        ("pad_to_multiple_of", PAD_TO_MULTIPLE_OF),
        ("n_action_bins", N_ACTION_BINS),
        ("output_projector_states", False),
        ("torch_dtype", "bfloat16"),
        ("text_config", tc),
        ("norm_stats", NORM_STATS),
        # project-specific: the tiny towers are not the real timm ids
        ("vla_vision_configs", vis),
    ])
    return cfg


# ------------------------------------------------------------ tokenizer ----

def load_reference_tokenizer(transformers, path):
    """transformers' LlamaTokenizerFast on Llama-2's tokenizer.json (gzipped
    allowed), with add_bos_token and the <PAD> = 32000 addition (§5)."""
    import tempfile
    with open(path, "rb") as f:
        raw = f.read()
    if path.endswith(".gz"):
        raw = gzip.decompress(raw)
    cls = getattr(transformers, "LlamaTokenizerFast", None) or transformers.LlamaTokenizer
    with tempfile.TemporaryDirectory() as d:
        fn = os.path.join(d, "tokenizer.json")
        with open(fn, "wb") as f:
            f.write(raw)
        kw = dict(tokenizer_file=fn, bos_token="<s>", eos_token="</s>", unk_token="<unk>",
                  add_bos_token=True, add_eos_token=False)
        try:
            tok = cls(legacy=True, **kw)        # 4.x: legacy=None only adds a warning
        except TypeError:
            tok = cls(**kw)
    tok.add_special_tokens({"pad_token": PAD_TOKEN})
    assert len(tok) == 32001 and tok.convert_tokens_to_ids(PAD_TOKEN) == 32000, len(tok)
    assert tok.convert_tokens_to_ids("\u2581") == TOKEN_29871
    return tok, f"{cls.__name__}({os.path.basename(path)}) of transformers {transformers.__version__}"


def prompt_ids(tok, instruction: str):
    """OpenVLA's prompt ids: the harness lower-cases the instruction (Python
    str.lower), the processor tokenises with BOS, predict_action appends 29871
    unless it is last (§5)."""
    prompt = PROMPT_TEMPLATE.format(instruction=instruction.lower())
    ids = list(tok(prompt)["input_ids"])
    assert ids[0] == LLM["bos_token_id"], ids[:3]
    if ids[-1] != TOKEN_29871:
        ids.append(TOKEN_29871)
    return prompt, ids


def check_tokenizer(tok, path):
    """The reference tokenizer against the JavaScript BPE encodings vendored
    next to tokenizer.json (a second, independent implementation)."""
    ref = os.path.join(os.path.dirname(path), "reference_encodings.json")
    with open(ref, encoding="utf-8") as f:
        refs = json.load(f)
    bad = [r["text"] for r in refs if tok(r["text"], add_special_tokens=False)["input_ids"] != r["ids"]]
    print(f"  tokenizer == llama-tokenizer-js on {len(refs) - len(bad)}/{len(refs)} reference texts")
    if bad:
        raise AssertionError(f"reference tokenizer differs from llama-tokenizer-js on {bad[:3]}")


# ------------------------------------------------------------ the cases ----

def run_case(M, idx, case, seed, versions):
    torch = M["torch"]
    dino, sigl, proj, llm = M["dino"], M["sigl"], M["proj"], M["llm"]
    L = LLM["num_hidden_layers"]
    d = LLM["hidden_size"]
    W, H, style = case["image"]
    ids = list(case["ids"])
    assert ids[0] == 1 and ids[-1] == TOKEN_29871
    print(f"== case {idx}: {W}x{H} style {style}, {len(ids)} ids, unnorm_key={case['unnorm_key']} ==")
    print(f"  prompt {case['prompt']!r}")
    print(f"  ids {ids}")

    img = make_image(W, H, style, seed)
    assert img.shape == (H, W, 3) and img.dtype == np.uint8
    pv, resize_note, resized, lut = preprocess(torch, img)
    x = pv.unsqueeze(0)

    with torch.inference_mode():
        f_d = tower_features(torch, dino, x[:, :3], DINO, "dino")
        f_s = tower_features(torch, sigl, x[:, 3:], SIGLIP, "siglip")
        fused = torch.cat([f_d, f_s], dim=-1)
        assert fused.shape == (1, NUM_PATCHES, FUSED)
        P = proj(fused)
        F_ = torch.nn.functional
        P_ref = F_.linear(F_.gelu(F_.linear(F_.gelu(F_.linear(fused, proj.fc1.weight, proj.fc1.bias)),
                                             proj.fc2.weight, proj.fc2.bias)), proj.fc3.weight, proj.fc3.bias)
        assert_exact("projector == F.linear/gelu chain", P, P_ref)
        assert P.shape == (1, NUM_PATCHES, d)

        E = llm.get_input_embeddings().weight
        ids_t = torch.tensor(ids, dtype=torch.long)
        embeds = torch.cat([E[ids_t[:1]][None], P, E[ids_t[1:]][None]], dim=1)   # §4.2
        N = embeds.shape[1]
        assert N == 1 + NUM_PATCHES + (len(ids) - 1)

        # ---- prefill with hooks capturing raw decoder-layer outputs
        captured = []

        def hook(_m, _inp, out):
            captured.append((out[0] if isinstance(out, (tuple, list)) else out).detach().clone())

        hs = [lay.register_forward_hook(hook) for lay in llm.model.layers]
        out = llm(inputs_embeds=embeds, use_cache=True, output_hidden_states=True, return_dict=True)
        for h_ in hs:
            h_.remove()
        assert len(captured) == L, len(captured)
        # The stored hidden states use a FIXED convention built from our own
        # capture (validated below against independent math); HF's
        # output_hidden_states tuple is only cross-checked, so a convention
        # change in some transformers version cannot silently alter the files.
        normed_last = llm.model.norm(captured[L - 1])
        hidden = [embeds] + captured[:L - 1] + [normed_last]
        hf_hs = out.hidden_states
        hf_conv = "unknown"
        if hf_hs is not None and len(hf_hs) == L + 1 and all(
                torch.equal(hf_hs[i], hidden[i]) for i in range(L)):
            if torch.equal(hf_hs[L], normed_last):
                hf_conv = "matches (last one has the final norm applied)"
            elif torch.equal(hf_hs[L], captured[L - 1]):
                hf_conv = "differs: HF's last hidden state is NOT normed in this version"
        print(f"  HF output_hidden_states vs stored convention: {hf_conv}")
        if not hf_conv.startswith("matches"):
            print("  [warn] HF output_hidden_states convention differs from the stored one "
                  f"(len {None if hf_hs is None else len(hf_hs)}); stored tensors keep the documented "
                  "convention")
        logits = out.logits
        assert logits.shape == (1, N, LLM["vocab_size"])
        assert_close("lm_head(final_norm(h)) == logits", normed_last @ llm.lm_head.weight.T, logits, 1e-5)

        # ---- independent Llama math
        m_outs, m_norm, m_logits = llama_manual(torch, llm, embeds)
        for i in range(L):
            assert_close(f"llama layer {i}: HF == independent math", captured[i], m_outs[i])
        assert_close("llama prefill logits: HF == independent math", logits, m_logits)

        # ---- greedy decode, manual loop with KV cache (§6.1)
        step_logits = [logits[0, -1].clone()]
        tokens = [greedy_id(step_logits[0])]
        pkv = out.past_key_values
        for k in range(1, ACTION_DIM):
            e = E[torch.tensor([tokens[-1]])][None]                # [1,1,d]
            pos = torch.tensor([[N - 1 + k]], dtype=torch.long)
            o = llm(inputs_embeds=e, past_key_values=pkv, use_cache=True, position_ids=pos,
                    return_dict=True)
            pkv = o.past_key_values
            step_logits.append(o.logits[0, -1].clone())
            tokens.append(greedy_id(step_logits[-1]))
        # cache-free cross-check of every step
        full = torch.cat([embeds, E[torch.tensor(tokens[:-1])][None]], dim=1)
        o_full = llm(inputs_embeds=full, use_cache=False, return_dict=True)
        _, _, m_full = llama_manual(torch, llm, full)
        for k in range(ACTION_DIM):
            assert_close(f"step {k} logits: cached == full forward", step_logits[k], o_full.logits[0, N - 1 + k])
            assert_close(f"step {k} logits: cached == independent math", step_logits[k], m_full[0, N - 1 + k])

    if LLM["eos_token_id"] in tokens[:-1]:
        print("  [warn] EOS generated before 7 tokens: HF generate() would stop early (spec §6.1); "
              "this reference always decodes 7 tokens")
    SL = torch.stack(step_logits)                                   # [7, V]
    top = torch.topk(SL, TOPK, dim=-1)
    gaps = (top.values[:, 0] - top.values[:, 1]).to(torch.float32)
    for k in range(ACTION_DIM):
        assert int(top.indices[k, 0]) == tokens[k] or float(gaps[k]) == 0.0
    a_norm, action = decode_actions(tokens, NORM_STATS[case["unnorm_key"]])
    print(f"  tokens={tokens}")
    print(f"  logit gaps={[round(float(g), 4) for g in gaps]}")
    print(f"  action_norm={np.round(a_norm, 6).tolist()}")
    print(f"  action={np.round(action, 6).tolist()}")
    print(f"  rms: dino {f_d.pow(2).mean().sqrt():.3f} siglip {f_s.pow(2).mean().sqrt():.3f} "
          f"proj {P.pow(2).mean().sqrt():.3f} logits std {logits[0, -1].std():.3f}")

    def f32(t):
        return t.detach().to(torch.float32).cpu().numpy()

    # Stored without duplicates (the C++ test rebuilds what is left out):
    # pixel_values from pixel_lut and the resized image (= input_image when the
    # input is 224x224), fused = concat(dino, siglip), inputs_embeds from its
    # text rows (BOS and ids[1:]) and the projector rows, hidden_states.0 =
    # inputs_embeds, and of hidden_states.L (final norm of every position) the
    # last row, the only one that feeds the logits.
    tensors = [("input_image", "U8", img)]
    if resized.shape != img.shape or not np.array_equal(resized, img):
        tensors.append(("resized_image", "U8", resized))
    tensors += [
        ("pixel_lut", "F32", f32(lut)),
        ("dino", "F32", f32(f_d[0])),
        ("siglip", "F32", f32(f_s[0])),
        ("projector", "F32", f32(P[0])),
        ("inputs_embeds.text", "F32", f32(torch.cat([embeds[0, :1], embeds[0, 1 + NUM_PATCHES:]]))),
    ]
    assert torch.equal(hidden[0], embeds) and torch.equal(fused, torch.cat([f_d, f_s], dim=-1))
    assert torch.equal(embeds[0, 1:1 + NUM_PATCHES], P[0])
    for i, h_ in enumerate(hidden[1:L], start=1):
        tensors.append((f"hidden_states.{i}", "F32", f32(h_[0])))
    tensors += [
        (f"hidden_states.{L}.last", "F32", f32(hidden[L][0, -1])),
        ("prefill_logits", "F32", f32(logits[0, -1])),
        ("decode_logits_topk", "F32", f32(top.values)),
        ("decode_logits_topk_ids", "I64", top.indices.cpu().numpy().astype(np.int64)),
        ("tokens", "I64", np.asarray(tokens, dtype=np.int64)),
        ("logit_gaps", "F32", f32(gaps)),
        ("action_norm", "F64", a_norm),
        ("action", "F64", action),
    ]
    meta = OrderedDict([
        ("golden_format_version", GOLDEN_FORMAT_VERSION),
        ("case", str(idx)),
        ("instruction", case["instruction"]),
        ("prompt", case["prompt"]),
        ("unnorm_key", case["unnorm_key"]),
        ("input_ids", json.dumps(ids)),
        ("input_ids_source", case["ids_source"]),
        ("input_ids_note", "BOS first; token 29871 already appended (predict_action rule, spec §5)"),
        ("image_size_wh", json.dumps([W, H])),
        ("image_resize", resize_note),
        ("seq_len", str(N)),
        ("layout", "inputs_embeds = [E[BOS], projector[0..255], E[ids[1:]]]; positions 0..N-1; causal"),
        ("decode", "greedy argmax over 32064 (lowest id on ties); step k>=1 feeds E[tokens[k-1]] "
                   "at position N-1+k with the KV cache; 1 prefill + 6 decode steps"),
        ("hidden_states_convention",
         "hidden_states.0 = inputs_embeds (not stored again); hidden_states.i (1<=i<L) = output of "
         f"decoder layer i-1; hidden_states.L (L={L}) = model.norm(output of layer L-1), i.e. the "
         "FINAL NORM IS APPLIED (HF output_hidden_states convention); only its last row is stored, "
         f"as hidden_states.{L}.last (the raw output of layer L-1 is not stored)"),
        ("pixel_values", "pixel_values[c, y, x] = pixel_lut[c, image[y, x, c % 3]] with image = "
                         "resized_image if present, else input_image (224x224: the resize is the "
                         "identity); [6, 224, 224], DINO-normalised channels 0-2, SigLIP 3-5"),
        ("fused", "concat(dino, siglip) along the feature axis (not stored)"),
        ("inputs_embeds", "rows [inputs_embeds.text[0], projector[0..255], inputs_embeds.text[1:]] "
                          "(stored as inputs_embeds.text: E[BOS] and E[ids[1:]])"),
        ("hf_output_hidden_states_check", hf_conv),
        ("decode_logits_topk", f"row k = top-{TOPK} logits of generated step k (row 0 = prefill last "
                               "position), descending; ids in decode_logits_topk_ids"),
        ("logit_gaps", "top1 - top2 logit per generated step"),
        ("precision", "float32 reference on CPU; weights are bf16 values upcast; pixel_values not "
                      "rounded to bf16"),
        ("cpu_numerics", json.dumps(PINNED_ENV)),
        ("attn_implementation", str(getattr(llm.config, "_attn_implementation", "?"))),
        ("versions", json.dumps(versions)),
    ])
    for k, v in versions.items():
        meta[f"version_{k}"] = str(v)
    # shape asserts of the issue
    shapes = {"pixel_lut": [6, 256], "resized_image": [IMG, IMG, 3],
              "dino": [NUM_PATCHES, DINO["embed_dim"]],
              "siglip": [NUM_PATCHES, SIGLIP["embed_dim"]], f"hidden_states.{L}.last": [d],
              "projector": [NUM_PATCHES, d], "inputs_embeds.text": [N - NUM_PATCHES, d],
              "prefill_logits": [LLM["vocab_size"]], "tokens": [7], "logit_gaps": [7],
              "action_norm": [7], "action": [7]}
    for n, _dt, a in tensors:
        if n in shapes:
            assert list(a.shape) == shapes[n], (n, a.shape)
        if n.startswith("hidden_states.") and not n.endswith(".last"):
            assert list(a.shape) == [N, d], (n, a.shape)
    summary = OrderedDict([
        ("file", f"case{idx}.safetensors.gz"), ("instruction", case["instruction"]),
        ("prompt", case["prompt"]), ("input_ids_source", case["ids_source"]),
        ("unnorm_key", case["unnorm_key"]), ("image_size_wh", [W, H]), ("input_ids", ids),
        ("seq_len", N), ("tokens", tokens), ("logit_gaps", [float(g) for g in gaps]),
        ("action", [float(a) for a in action]),
    ])
    extras = dict(pv=pv, P=P, embeds=embeds, ids=ids, tokens=tokens, step_logits=step_logits)
    return tensors, meta, summary, extras


# ---------------------------------------------------------- batched cases --

def check_batch(M, case_ids, extras):
    """One batched forward of several single cases: towers and projector on a
    [B, 6, 224, 224] batch, one right-padded LLM prefill with an attention mask,
    and batched KV-cached decode steps (per-item positions).  Every item must
    equal its single-case run (rtol 1e-5: only the summation order differs)
    and generate the same tokens."""
    torch = M["torch"]
    dino, sigl, proj, llm = M["dino"], M["sigl"], M["proj"], M["llm"]
    B = len(case_ids)
    ex = [extras[i] for i in case_ids]
    print(f"== batch of cases {case_ids} ==")
    with torch.inference_mode():
        x = torch.stack([e["pv"] for e in ex])
        kd, ks = DINO["taken_block"], SIGLIP["taken_block"]
        f_d = dino.get_intermediate_layers(x[:, :3], n=[kd], reshape=False, return_prefix_tokens=False,
                                           norm=False)[0]
        f_s = sigl.get_intermediate_layers(x[:, 3:], n=[ks], reshape=False, return_prefix_tokens=False,
                                           norm=False)[0]
        P = proj(torch.cat([f_d, f_s], dim=-1))
        for j, e in enumerate(ex):
            assert_close(f"batch item {j} (case {case_ids[j]}): projector == single", P[j], e["P"][0], 1e-5)
        Ns = [e["embeds"].shape[1] for e in ex]
        Nmax, d = max(Ns), LLM["hidden_size"]
        emb = torch.zeros(B, Nmax, d)
        mask = torch.zeros(B, Nmax, dtype=torch.long)
        E = llm.get_input_embeddings().weight
        for j, e in enumerate(ex):
            emb[j, :Ns[j]] = e["embeds"][0]
            emb[j, 1:1 + NUM_PATCHES] = P[j]          # the batched projector output
            mask[j, :Ns[j]] = 1
        pos = torch.clamp(torch.cumsum(mask, dim=1) - 1, min=0)
        out = llm(inputs_embeds=emb, attention_mask=mask, position_ids=pos, use_cache=True,
                  return_dict=True)
        pkv = out.past_key_values
        toks = [[greedy_id(out.logits[j, Ns[j] - 1])] for j in range(B)]
        for j, e in enumerate(ex):
            assert_close(f"batch item {j}: prefill logits == single", out.logits[j, Ns[j] - 1],
                         e["step_logits"][0], 1e-5)
        for k in range(1, ACTION_DIM):
            e_in = E[torch.tensor([t[-1] for t in toks])][:, None]     # [B,1,d]
            mask = torch.cat([mask, torch.ones(B, 1, dtype=torch.long)], dim=1)
            p_ids = torch.tensor([[Ns[j] - 1 + k] for j in range(B)])
            o = llm(inputs_embeds=e_in, attention_mask=mask, position_ids=p_ids, past_key_values=pkv,
                    use_cache=True, return_dict=True)
            pkv = o.past_key_values
            for j, e in enumerate(ex):
                assert_close(f"batch item {j}: step {k} logits == single", o.logits[j, -1],
                             e["step_logits"][k], 1e-5)
                toks[j].append(greedy_id(o.logits[j, -1]))
        for j, e in enumerate(ex):
            assert toks[j] == e["tokens"], (case_ids[j], toks[j], e["tokens"])
    print(f"  batched tokens == single-case tokens: {toks}")
    return OrderedDict([("cases", list(case_ids)), ("tokens", toks),
                        ("reference_check", "batched towers/projector/prefill/decode == single cases "
                                            "(rtol 1e-5), identical tokens")])


# -------------------------------------------------------- full manifest ----

def build_manifest(args, tiny_names=None):
    torch, timm, transformers = _import_stack()
    print("== full-size openvla-7b manifest on the META device ==")
    meta_dev = torch.device("meta")
    entries = []
    counts = OrderedDict()
    if hasattr(meta_dev, "__enter__"):          # torch >= 2.0
        meta_ctx = meta_dev
    else:                                       # torch 1.x: accelerate moves each new tensor to meta
        from accelerate import init_empty_weights
        meta_ctx = init_empty_weights(include_buffers=True)
        print("  torch < 2.0: building on the meta device through accelerate.init_empty_weights")
    with meta_ctx:
        dino, how_d = build_tower(timm, torch, "dino", tiny=False)
        sigl, how_s = build_tower(timm, torch, "siglip", tiny=False)
        Projector = make_projector_class(torch)
        proj = Projector(2176, 4096)
        cfg = make_llama_config(transformers, full=True)
        try:
            llm = transformers.LlamaForCausalLM(cfg)
        except Exception as e:
            print(f"  [warn] LlamaForCausalLM on the meta device failed ({e!r}); "
                  "retrying with accelerate.init_empty_weights()")
            from accelerate import init_empty_weights
            with init_empty_weights():
                llm = transformers.LlamaForCausalLM(cfg)
    print(f"  DINO   : {how_d}")
    print(f"  SigLIP : {how_s}")
    for kind, mod in (("dino", dino), ("siglip", sigl), ("projector", proj), ("llm", llm)):
        n_kind = 0
        for key, t in mod.state_dict().items():
            if "inv_freq" in key or "rotary_emb" in key:
                continue
            assert t.is_meta, f"{key} was materialised"
            name = openvla_name(kind, key)
            entries.append(OrderedDict([("name", name), ("shape", [int(s) for s in t.shape]),
                                        ("dtype", "BF16")]))
            n_kind += t.numel()
        counts[kind] = n_kind
    total = sum(counts.values())
    names = {e["name"]: e["shape"] for e in entries}
    assert len(names) == len(entries), "duplicate names"
    for n, shp in [
        ("vision_backbone.featurizer.cls_token", [1, 1, 1024]),
        ("vision_backbone.featurizer.reg_token", [1, 4, 1024]),
        ("vision_backbone.featurizer.pos_embed", [1, 256, 1024]),
        ("vision_backbone.featurizer.blocks.23.ls2.scale_factor", [1024]),
        ("vision_backbone.featurizer.blocks.0.mlp.fc1.weight", [4096, 1024]),
        ("vision_backbone.featurizer.norm.weight", [1024]),
        ("vision_backbone.fused_featurizer.pos_embed", [1, 256, 1152]),
        ("vision_backbone.fused_featurizer.blocks.26.attn.qkv.weight", [3456, 1152]),
        ("vision_backbone.fused_featurizer.blocks.0.mlp.fc1.weight", [4304, 1152]),
        ("vision_backbone.fused_featurizer.attn_pool.latent", [1, 1, 1152]),
        ("projector.fc1.weight", [8704, 2176]), ("projector.fc2.weight", [4096, 8704]),
        ("projector.fc3.weight", [4096, 4096]),
        ("language_model.model.embed_tokens.weight", [32064, 4096]),
        ("language_model.model.layers.31.mlp.down_proj.weight", [4096, 11008]),
        ("language_model.model.norm.weight", [4096]),
        ("language_model.lm_head.weight", [32064, 4096]),
    ]:
        assert names.get(n) == shp, f"manifest: {n} is {names.get(n)}, expected {shp}"
    if tiny_names is not None:
        pt, pf = {name_pattern(n) for n in tiny_names}, {name_pattern(n) for n in names}
        if pt != pf:
            raise AssertionError(f"tiny/full naming differs: only tiny {sorted(pt - pf)[:10]}, "
                                 f"only full {sorted(pf - pt)[:10]}")
        print("  tiny checkpoint and full manifest share the same name patterns: OK")
    for k, v in counts.items():
        print(f"  params {k:<10s} {v:,}")
    match = total == EXPECTED_7B_PARAMS
    print(f"  TOTAL parameters {total:,}  (spec §7.1: {EXPECTED_7B_PARAMS:,}) -> "
          f"{'MATCH' if match else 'MISMATCH'}")
    doc = OrderedDict([
        ("tensors", entries),
        ("total_parameters", total),
        ("expected_total_parameters", EXPECTED_7B_PARAMS),
        ("parameter_counts", counts),
        ("source", f"make_golden.py on meta device; {how_d}; {how_s}; LlamaConfig() + vocab 32064 / pad 32000"),
        ("versions", _versions()),
    ])
    os.makedirs(os.path.dirname(os.path.abspath(args.manifest)), exist_ok=True)
    with open(args.manifest, "w") as f:
        # one tensor a line: small and diffable
        head = json.dumps(OrderedDict((k, v) for k, v in doc.items() if k != "tensors"), indent=1)
        f.write('{\n "tensors": [\n')
        f.write(",\n".join("  " + json.dumps(e) for e in entries))
        f.write("\n ],\n" + head[2:] + "\n")
    print(f"  wrote {args.manifest} ({len(entries)} tensors)")
    return match


# ----------------------------------------------------------------- main ----

def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", help="output directory for the tiny checkpoint + golden cases")
    ap.add_argument("--manifest", help="write the full-size openvla-7b tensor manifest JSON here")
    ap.add_argument("--seed", type=int, default=20240613)
    ap.add_argument("--threads", type=int, default=1,
                    help="torch threads (default 1: the output depends on the thread count)")
    ap.add_argument("--tokenizer", default=DEFAULT_TOKENIZER,
                    help="Llama-2 tokenizer.json(.gz) giving the cases' ids (default: the vendored one)")
    args = ap.parse_args(argv)
    if not args.out and not args.manifest:
        ap.error("nothing to do: give --out and/or --manifest")

    t0 = time.time()
    versions = _versions()
    print("== versions ==")
    for k, v in versions.items():
        print(f"  {k:<13s} {v}")
    print(f"  cpu numerics  {dict(PINNED_ENV)}, torch threads {args.threads}")
    torch, _, _ = _import_stack()
    torch.set_num_threads(max(1, args.threads))
    torch.set_grad_enabled(False)

    tiny_names = None
    if args.out:
        os.makedirs(args.out, exist_ok=True)
        M = build_tiny(args)
        tiny_names, _, _ = write_checkpoint(M, args.out)
        cfg = make_config_json(M)
        with open(os.path.join(args.out, "config.json"), "w") as f:
            json.dump(cfg, f, indent=2)
            f.write("\n")
        print("== reference tokenizer ==")
        tok, tok_source = load_reference_tokenizer(M["transformers"], args.tokenizer)
        print(f"  {tok_source}")
        check_tokenizer(tok, args.tokenizer)
        summaries = []
        extras = []
        for i, case in enumerate(CASES):
            case = dict(case)
            case["prompt"], case["ids"] = prompt_ids(tok, case["instruction"])
            case["ids_source"] = tok_source
            if "spec_ids" in case:
                assert case["ids"] == case["spec_ids"], (i, case["ids"], case["spec_ids"])
                case["ids_source"] += f"; equal to {case['spec_source']}"
            tensors, meta, summary, extra = run_case(M, i, case, args.seed, versions)
            extras.append(extra)
            raw = safetensors_bytes(tensors, meta)
            _, parsed = parse_safetensors(raw)                 # read-back self-check
            for n, dt, a in tensors:
                got = st_array(*parsed[n])
                assert got.shape == tuple(a.shape) and np.array_equal(got, np.asarray(a)), n
            write_gzip(os.path.join(args.out, f"case{i}.safetensors.gz"), raw)
            summaries.append(summary)
        batches = [check_batch(M, b, extras) for b in BATCHES]
        with open(os.path.join(args.out, "cases.json"), "w") as f:
            json.dump(OrderedDict([("golden_format_version", GOLDEN_FORMAT_VERSION),
                                   ("versions", versions), ("cpu_numerics", PINNED_ENV),
                                   ("cases", summaries), ("batches", batches)]), f, indent=1)
            f.write("\n")
        # MANIFEST.txt
        files = sorted(fn for fn in os.listdir(args.out)
                       if fn != "MANIFEST.txt" and os.path.isfile(os.path.join(args.out, fn)))
        lines = []
        total = 0
        for fn in files:
            p = os.path.join(args.out, fn)
            sz = os.path.getsize(p)
            total += sz
            lines.append(f"{sha256_file(p)}  {sz:>9d}  {fn}")
        with open(os.path.join(args.out, "MANIFEST.txt"), "w") as f:
            f.write(f"# golden format {GOLDEN_FORMAT_VERSION}; sha256  size(bytes)  file\n")
            f.write("\n".join(lines) + "\n")
        print("== written ==")
        print("\n".join("  " + ln for ln in lines))
        print(f"  total {total:,} bytes")

    ok = True
    if args.manifest:
        ok = build_manifest(args, tiny_names)
    print(f"== done in {time.time() - t0:.1f}s ==")
    if not ok:
        print("ERROR: full-size parameter count does not match spec §7.1 (manifest written anyway)")
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
