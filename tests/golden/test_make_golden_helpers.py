"""Unit tests of the torch-free helpers of make_golden.py (numpy only).

Run:  python3 -m unittest tests/golden/test_make_golden_helpers.py -v
(skipped when numpy is not installed).
"""

import gzip
import io
import json
import os
import struct
import sys
import tempfile
import unittest

try:
    import numpy as np
except ImportError:  # pragma: no cover
    np = None

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
if np is not None:
    import make_golden as mg


@unittest.skipIf(np is None, "numpy not installed")
class Bf16(unittest.TestCase):
    def test_spec_constants(self):
        # §1.2: nominal ImageNet stats round to the effective constants
        got = mg.round_to_bf16(np.array([0.485, 0.456, 0.406, 0.229, 0.224, 0.225], np.float32))
        self.assertEqual(got.tolist(), list(mg.DINO_MEAN) + list(mg.DINO_STD))

    def test_ties_to_even(self):
        one = np.float32(1.0)
        ulp = np.float32(2.0 ** -7)
        half = np.float32(2.0 ** -8)
        x = np.array([one + half, one + ulp + half, -(one + half)], np.float32)
        self.assertEqual(mg.round_to_bf16(x).tolist(), [1.0, 1.0 + 2 * 2.0 ** -7, -1.0])

    def test_bytes(self):
        x = np.array([1.0, -2.0, 0.484375], np.float32)
        self.assertEqual(mg.bf16_bytes(x), bytes([0x80, 0x3F, 0x00, 0xC0, 0xF8, 0x3E]))
        with self.assertRaises(ValueError):
            mg.bf16_bytes(np.array([0.1], np.float32))


@unittest.skipIf(np is None, "numpy not installed")
class SafeTensors(unittest.TestCase):
    def test_roundtrip_and_layout(self):
        t = [("a", "BF16", mg.round_to_bf16(np.arange(6, dtype=np.float32).reshape(2, 3) / 7)),
             ("b", "F32", np.linspace(0, 1, 5, dtype=np.float32)),
             ("c", "I64", np.array([31744, 2], np.int64)),
             ("d", "U8", np.arange(12, dtype=np.uint8).reshape(2, 2, 3)),
             ("e", "F64", np.array([0.5, -1.25]))]
        raw = mg.safetensors_bytes(t, {"format": "pt", "x": "y"})
        (hlen,) = struct.unpack("<Q", raw[:8])
        self.assertEqual((8 + hlen) % 8, 0)
        hdr = json.loads(raw[8:8 + hlen])
        self.assertEqual(list(hdr)[0], "__metadata__")
        self.assertEqual(hdr["__metadata__"], {"format": "pt", "x": "y"})
        self.assertEqual(hdr["a"], {"dtype": "BF16", "shape": [2, 3], "data_offsets": [0, 12]})
        meta, parsed = mg.parse_safetensors(raw)
        self.assertEqual(meta["x"], "y")
        for n, dt, a in t:
            got = mg.st_array(*parsed[n])
            self.assertEqual(parsed[n][0], dt)
            np.testing.assert_array_equal(got, a)

    def test_metadata_must_be_strings(self):
        with self.assertRaises(TypeError):
            mg.safetensors_bytes([], {"n": 1})

    def test_gzip_deterministic(self):
        with tempfile.TemporaryDirectory() as d:
            p1, p2 = os.path.join(d, "1.gz"), os.path.join(d, "2.gz")
            mg.write_gzip(p1, b"hello" * 100)
            mg.write_gzip(p2, b"hello" * 100)
            with open(p1, "rb") as f1, open(p2, "rb") as f2:
                b1, b2 = f1.read(), f2.read()
            self.assertEqual(b1, b2)
            self.assertEqual(gzip.decompress(b1), b"hello" * 100)


@unittest.skipIf(np is None, "numpy not installed")
class Actions(unittest.TestCase):
    def test_bins(self):
        st = {"action": {"q01": [-1.0] * 7, "q99": [1.0] * 7, "mask": [True] * 6 + [False]}}
        ids = [31744, 31745, 31999, 32000, 31872, 100, 31744]
        a_norm, a = mg.decode_actions(ids, st)
        c = lambda k: -1 + (2 * k + 1) / 255.0
        np.testing.assert_allclose(a_norm, [c(254), c(254), c(0), c(0), c(127), c(254), c(254)],
                                   atol=1e-12)
        self.assertAlmostEqual(a_norm[0], 254 / 255, places=12)   # §10: 0.996078431
        self.assertEqual(a_norm[4], 0.0)
        np.testing.assert_allclose(a, a_norm, atol=1e-12)          # q01/q99 = -1/1 -> identity
        self.assertEqual(a.dtype, np.float64)

    def test_mask(self):
        st = mg.NORM_STATS["bridge_orig"]
        a_norm, a = mg.decode_actions([31744] * 7, st)
        q01, q99 = np.array(st["action"]["q01"]), np.array(st["action"]["q99"])
        exp = 0.5 * (a_norm + 1) * (q99 - q01) + q01
        np.testing.assert_allclose(a[:6], exp[:6], rtol=0, atol=0)
        self.assertEqual(a[6], a_norm[6])                        # gripper passes through


@unittest.skipIf(np is None, "numpy not installed")
class Misc(unittest.TestCase):
    def test_names(self):
        self.assertEqual(mg.openvla_name("dino", "blocks.3.ls1.gamma"),
                         "vision_backbone.featurizer.blocks.3.ls1.scale_factor")
        self.assertEqual(mg.openvla_name("dino", "reg_token"), "vision_backbone.featurizer.reg_token")
        self.assertEqual(mg.openvla_name("siglip", "attn_pool.kv.weight"),
                         "vision_backbone.fused_featurizer.attn_pool.kv.weight")
        self.assertEqual(mg.openvla_name("llm", "model.layers.0.self_attn.q_proj.weight"),
                         "language_model.model.layers.0.self_attn.q_proj.weight")
        self.assertEqual(mg.name_pattern("language_model.model.layers.12.mlp.up_proj.weight"),
                         "language_model.model.layers.{i}.mlp.up_proj.weight")

    def test_ids(self):
        for ids in (mg.IDS_BOWL, mg.IDS_SOUP, mg.IDS_BOWL_SHORT):
            self.assertEqual(ids[0], 1)
            self.assertEqual(ids[-1], 29871)
        self.assertEqual(len(mg.IDS_BOWL), 35)
        self.assertEqual(len(mg.IDS_SOUP), 29)

    def test_images(self):
        for (w, h, s) in [c["image"] for c in mg.CASES]:
            a = mg.make_image(w, h, s, 1)
            b = mg.make_image(w, h, s, 1)
            self.assertEqual(a.shape, (h, w, 3))
            self.assertEqual(a.dtype, np.uint8)
            np.testing.assert_array_equal(a, b)
            self.assertGreater(len(np.unique(a.reshape(-1, 3), axis=0)), 1000)  # not flat
        self.assertTrue(any(c["image"][:2] != (224, 224) for c in mg.CASES))

    def test_random_params(self):
        v = mg.random_param("language_model.lm_head.weight", (32064, 64), 1)
        self.assertEqual(sorted(np.unique(v[:31744]).tolist()), [-0.125, 0.125])
        self.assertEqual(sorted(np.unique(v[31744:32000]).tolist()), [-0.1875, 0.1875])
        self.assertEqual(len({r.tobytes() for r in v}), 32064)       # no two rows alike
        np.testing.assert_array_equal(mg.round_to_bf16(v), v)
        e = mg.random_param("language_model.model.embed_tokens.weight", (32064, 64), 1)
        self.assertEqual(sorted(np.unique(e).tolist()), [-1.0, 1.0])
        self.assertEqual(len({r.tobytes() for r in e}), 32064)
        q = mg.random_param("language_model.model.layers.0.self_attn.q_proj.weight", (64, 64), 1)
        np.testing.assert_array_equal(mg.round_significand(q, mg.WEIGHT_SIGNIFICANT_BITS), q)
        np.testing.assert_array_equal(mg.round_to_bf16(q), q)
        self.assertGreater(len(np.unique(q)), 40)
        for n, shp in [("vision_backbone.featurizer.blocks.0.ls1.scale_factor", (64,)),
                       ("vision_backbone.featurizer.blocks.0.norm1.weight", (64,)),
                       ("language_model.model.layers.0.input_layernorm.weight", (64,))]:
            x = mg.random_param(n, shp, 1)
            self.assertTrue(0.5 < x.min() and x.max() < 1.5 and x.std() > 0.05, n)
        w = mg.random_param("projector.fc1.weight", (640, 160), 1)
        self.assertAlmostEqual(float(w.std()), 1 / np.sqrt(160), delta=0.01)
        b = mg.random_param("projector.fc1.bias", (640,), 1)
        self.assertTrue(np.all(b != 0) or np.mean(b != 0) > 0.99)
        with self.assertRaises(ValueError):
            mg.random_param("something.unknown", (3,), 1)

    def test_round_significand(self):
        x = np.array([1.0, 1.1, 1.2, 1.3, -1.4, 3.0, 0.0, 1e-3, 1.875, 1.9375], np.float32)
        got = mg.round_significand(x, 3)
        self.assertEqual(got[:6].tolist(), [1.0, 1.0, 1.25, 1.25, -1.5, 3.0])
        self.assertEqual(got[6], 0.0)
        self.assertEqual(got[8], 2.0)            # 1.875 = 1.111b: ties to even -> 10.0b
        self.assertEqual(got[9], 2.0)
        np.testing.assert_array_equal(mg.round_to_bf16(got), got)
        m, _ = np.frexp(got[got != 0])
        np.testing.assert_array_equal(m * 8, np.round(m * 8))  # at most 3 significant bits

    def test_config_keys(self):
        vis = [mg.DINO, mg.SIGLIP]
        self.assertEqual([c["taken_block"] for c in vis], [2, 2])
        self.assertEqual(mg.FUSED, 160)


if __name__ == "__main__":
    unittest.main()
