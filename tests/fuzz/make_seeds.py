#!/usr/bin/env python3
"""Writes the committed seed corpora of the fuzz targets (tests/fuzz/corpus/<target>/).

Standard library only. Usage: tests/fuzz/make_seeds.py MODEL_DIR
MODEL_DIR: the embedded tiny model (build/models/openvla-tiny), whose config.json and
dataset_statistics.json seed the checkpoint target. The input formats are described at the top
of request_fuzzer.cc and checkpoint_fuzzer.cc.
"""
import base64
import json
import os
import struct
import sys
import zlib

HERE = os.path.dirname(os.path.abspath(__file__))

# An 12x8 baseline JPEG (OpenCV imencode, quality 50) of a colour gradient.
TINY_JPEG = bytes.fromhex(
    "ffd8ffe000104a46494600010100000100010000ffdb004300100b0c0e0c0a100e0d0e1211101318281a18161618"
    "3123251d283a333d3c3933383740485c4e404457453738506d51575f626768673e4d71797064785c656763ffdb00"
    "43011112121815182f1a1a2f63423842636363636363636363636363636363636363636363636363636363636363"
    "6363636363636363636363636363636363636363ffc00011080008000c03012200021101031101ffc4001f000001"
    "0501010101010100000000000000000102030405060708090a0bffc400b510000201030302040305050404000001"
    "7d01020300041105122131410613516107227114328191a1082342b1c11552d1f02433627282090a161718191a25"
    "262728292a3435363738393a434445464748494a535455565758595a636465666768696a737475767778797a8384"
    "85868788898a92939495969798999aa2a3a4a5a6a7a8a9aab2b3b4b5b6b7b8b9bac2c3c4c5c6c7c8c9cad2d3d4d5"
    "d6d7d8d9dae1e2e3e4e5e6e7e8e9eaf1f2f3f4f5f6f7f8f9faffc4001f0100030101010101010101010000000000"
    "000102030405060708090a0bffc400b5110002010204040304070504040001027700010203110405213106124151"
    "0761711322328108144291a1b1c109233352f0156272d10a162434e125f11718191a262728292a35363738393a43"
    "4445464748494a535455565758595a636465666768696a737475767778797a82838485868788898a929394959697"
    "98999aa2a3a4a5a6a7a8a9aab2b3b4b5b6b7b8b9bac2c3c4c5c6c7c8c9cad2d3d4d5d6d7d8d9dae2e3e4e5e6e7e8"
    "e9eaf2f3f4f5f6f7f8f9faffda000c03010002110311003f00ab1e89fecd585d138fbb4514b2ec454e5dcca78aab"
    "dcffd9")


def png(width, height):
    """A width x height 8-bit RGB PNG of a gradient."""
    rows = []
    for y in range(height):
        rows.append(b"\0" + b"".join(bytes((x * 40 % 256, y * 60 % 256, 99)) for x in range(width)))
    raw = b"".join(rows)

    def chunk(kind, data):
        body = kind + data
        return struct.pack(">I", len(data)) + body + struct.pack(">I", zlib.crc32(body))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(raw)) +
            chunk(b"IEND", b""))


# --- protobuf wire format (just what the seeds need) ------------------------------------------
def varint(v):
    out = b""
    while True:
        b = v & 0x7F
        v >>= 7
        if v:
            out += bytes((b | 0x80,))
        else:
            return out + bytes((b,))


def f_varint(num, v):
    return varint(num << 3) + varint(v)


def f_bytes(num, data):
    if isinstance(data, str):
        data = data.encode()
    return varint(num << 3 | 2) + varint(len(data)) + data


def f_double(num, v):
    return varint(num << 3 | 1) + struct.pack("<d", v)


def image_encoded(data):
    return f_bytes(1, data)


def image_raw(width, height):
    rgb = bytes((i * 7) % 256 for i in range(width * height * 3))
    return f_bytes(2, f_bytes(1, rgb) + f_varint(2, width) + f_varint(3, height))


SESSION = "0123456789abcdef0123456789abcdef"


def step(image, session=SESSION, timestep=3):
    return f_bytes(1, session) + f_varint(2, timestep) + f_bytes(3, image)


def start(instruction="pick up the red block", session=SESSION):
    params = (f_varint(1, 12) + f_varint(2, 40) + f_double(4, 0.9) + f_double(9, 0.5) +
              f_varint(12, 64) + f_varint(13, 4) + f_varint(14, 1))
    return (f_bytes(1, instruction) + f_bytes(2, "bridge_orig") + f_bytes(3, session) +
            f_varint(4, 2) + f_bytes(5, params) + f_varint(6, 2) + f_varint(7, 3))


def request_seeds():
    jpeg, small_png = TINY_JPEG, png(6, 5)
    predict = f_bytes(1, image_encoded(small_png)) + f_bytes(2, "open the drawer")
    return {
        # Inputs that once failed (fixed): an invalid instruction replaced by a later valid one
        # (the server must still refuse it), and a scalar set to 0 after a non-zero value.
        "regress_invalid_utf8_then_valid_value": base64.b64decode(
            "AgoVcGljayBYWFhYcGljayBYWFhYWOVYWFhYWFhYWFhYWFhYWFhYWFhYWFhYWFhYWFhYWFhYWFh1AFhYWFhY"
            "WFhYWFhYWFhYWFhYWFhYWFhYWFhYWFhYWFhYWFhYdXBY5VhYWFhYWFhYAgoVcGljayB1cCB0aGUgcmVkIGJs"
            "b2NrEgtYWFhYWFhicmlkWFhn"),
        "regress_zero_after_nonzero_scalar": base64.b64decode(
            "AgoKSFRUUCgoKCgoKAkQAAAAODg4ODg4ODg4ODg4KCgowK9gOAA="),
        "step_jpeg": b"\0" + step(image_encoded(jpeg)),
        "step_png": b"\0" + step(image_encoded(small_png)),
        "step_raw": b"\0" + step(image_raw(4, 3)),
        "step_session_not_utf8": b"\0" + step(image_raw(2, 2), session=b"\xff\xfe"),
        "predict_png": b"\1" + predict,
        "start_params": b"\2" + start(),
        "start_instruction_not_utf8": b"\2" + f_bytes(1, b"pick \xc0\xaf up"),
        "stream_start": b"\3" + f_bytes(1, start()),
        "stream_step_jpeg": b"\3" + f_bytes(2, step(image_encoded(jpeg), session="")),
    }


# --- checkpoint directories -------------------------------------------------------------------
def safetensors(tensors, metadata=None):
    """tensors: [(name, dtype, shape, bytes)] → a safetensors file."""
    header, data = {}, b""
    if metadata:
        header["__metadata__"] = metadata
    for name, dtype, shape, payload in tensors:
        header[name] = {"dtype": dtype, "shape": shape, "data_offsets": [len(data), len(data) + len(payload)]}
        data += payload
    text = json.dumps(header, separators=(",", ":")).encode()
    return struct.pack("<Q", len(text)) + text + data


SEP = b"\n@@@@\n"


def checkpoint_seeds(model_dir):
    with open(os.path.join(model_dir, "config.json"), "rb") as f:
        config = f.read()
    with open(os.path.join(model_dir, "dataset_statistics.json"), "rb") as f:
        stats = f.read()
    f32 = ("a.weight", "F32", [2, 3], struct.pack("<6f", *range(6)))
    bf16 = ("b.weight", "BF16", [4], struct.pack("<4H", 0x3F80, 0x4000, 0xBF80, 0))
    f16 = ("c.bias", "F16", [1, 2], struct.pack("<2H", 0x3C00, 0xC000))
    i64 = ("d.index", "I64", [2], struct.pack("<2q", 1, -1))
    single = safetensors([f32, bf16, f16, i64], {"format": "pt"})
    shard1, shard2 = safetensors([f32, bf16]), safetensors([f16])
    index = json.dumps({"metadata": {"total_size": 40}, "weight_map": {
        "a.weight": "model-00001-of-00002.safetensors", "b.weight": "model-00001-of-00002.safetensors",
        "c.bias": "model-00002-of-00002.safetensors"}}).encode()
    def with_text(key, value):  # config.json with text_config[key] = value (written as given)
        c = json.loads(config)
        c["text_config"][key] = "@VALUE@"
        return json.dumps(c, indent=1).encode().replace(b'"@VALUE@"', value) + SEP + stats

    return {
        # Inputs that once failed (fixed): a float beyond int, an integer that wrapped to a
        # valid size, a layer count that made the tensor table exhaust memory...
        "regress_float_dimension": with_text("hidden_size", b"1e300"),
        "regress_wrapping_dimension": with_text("hidden_size", b"4294967424"),
        "regress_huge_layer_count": with_text("num_hidden_layers", b"200000000"),
        # ...and an index naming a shard longer than a file name may be (the loader threw).
        "regress_long_shard_name": config + SEP + SEP + json.dumps(
            {"weight_map": {"a.weight": "model-" + "X" * 300 + ".safetensors"}}).encode(),
        "config_and_stats": config + SEP + stats,
        "config_only": config,
        "single_file": config + SEP + stats + SEP + SEP + b"model.safetensors\n" + single,
        "sharded": (config + SEP + SEP + index + SEP + b"model-00001-of-00002.safetensors\n" + shard1 +
                    SEP + b"model-00002-of-00002.safetensors\n" + shard2),
        "safetensors_only": SEP + SEP + SEP + b"model.safetensors\n" + single,
    }


def write(target, seeds):
    out = os.path.join(HERE, "corpus", target)
    os.makedirs(out, exist_ok=True)
    for name, data in seeds.items():
        with open(os.path.join(out, name), "wb") as f:
            f.write(data)
    print(f"{out}: {len(seeds)} seeds")


def main():
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    write("request_fuzzer", request_seeds())
    write("checkpoint_fuzzer", checkpoint_seeds(sys.argv[1]))


if __name__ == "__main__":
    main()
