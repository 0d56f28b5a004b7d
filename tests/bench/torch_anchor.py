#!/usr/bin/env python3
"""The PyTorch anchor for vla-bench: what a user would run instead of our engine.

OpenVLA-7B shapes with random bf16 weights made directly on the GPU:
  * timm towers vit_large_patch14_reg4_dinov2.lvd142m and vit_so400m_patch14_siglip_224
    (pretrained=False, num_classes=0, img_size=224, act_layer=None), features from the
    second-to-last block with get_intermediate_layers(n=[len(blocks) - 2]) as OpenVLA does
    (openvla-spec.md §2.2-§2.3; timm 1.0 still runs every block, as timm 0.9 did);
  * the fused-GELU-MLP projector 2176 -> 8704 -> 4096 -> 4096;
  * transformers LlamaForCausalLM (Llama-2-7B defaults, vocab 32064, pad 32000), SDPA;
  * the prompt [BOS | 256 visual | 34 text ids] = 291 positions (spec §5 test vector 1) as
    inputs_embeds, 7 greedy tokens with generate(min_new_tokens=max_new_tokens=7,
    do_sample=False), once with the default dynamic cache and once with
    cache_implementation="static" (transformers compiles the decode step then).

Timings (CUDA-synchronised host clock, after warmup): vision (towers + projector + prompt
embedding assembly), prefill (generate call up to the first token, via a StoppingCriteria that
synchronises and stamps the time at every token), each of the 6 decode passes, generate total,
and step = vision + generate. The input is a random bf16 pixel tensor already on the GPU
(image decoding and preprocessing are not timed, as in vla-bench's step_ms).

Usage (on the GPU machine):
    python3 tests/bench/torch_anchor.py --json $OUT/torch_anchor.json \
        --batch 1,8,16,32 --modes dynamic,static --steps 5 --time-budget 300

Writes the JSON after every configuration, so a run cut short keeps what it measured.
Needs: torch (CUDA), timm, transformers. Written for torch 2.11, timm 1.0.29,
transformers 5.17 and defensive about older/newer spellings.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import platform
import sys
import time
import traceback

IMG = 224
PATCH = 14
NUM_PATCHES = (IMG // PATCH) ** 2
DINO_ID = "vit_large_patch14_reg4_dinov2.lvd142m"
SIGLIP_ID = "vit_so400m_patch14_siglip_224"
VOCAB = 32064
PAD_ID = 32000
ACTION_TOKENS = 7
# Llama-2 ids of spec §5 test vector 1: BOS, 33 text ids, trailing 29871 (35 in all).
PROMPT_IDS = [1, 512, 29901, 1724, 3158, 881, 278, 19964, 2125, 304, 5839, 701, 278,
              4628, 12580, 29880, 1546, 278, 15284, 322, 278, 364, 420, 9089, 322,
              2058, 372, 373, 278, 15284, 29973, 13, 3744, 29901, 29871]


DEVICE = "cuda"   # --device; "cpu" only for smoke runs (python3 torch_anchor.py --device cpu --tiny)
TINY = False      # --tiny: small widths and depths, same code path


def sync():
    import torch
    if DEVICE.startswith("cuda"):
        torch.cuda.synchronize()


def log(*a):
    print("[torch_anchor]", *a, file=sys.stderr, flush=True)


def summary(v):
    if not v:
        return None
    s = sorted(v)
    n = len(s)

    def pct(q):
        pos = q * (n - 1)
        lo = int(pos)
        hi = min(lo + 1, n - 1)
        return s[lo] + (pos - lo) * (s[hi] - s[lo])

    return {"mean": sum(s) / n, "p50": pct(0.5), "p90": pct(0.9), "min": s[0], "max": s[-1]}


# ----------------------------------------------------------------------------- models ----

def build_tower(torch, timm, which):
    """timm tower on the GPU in bf16, random init (no download)."""
    mid = DINO_ID if which == "dino" else SIGLIP_ID
    kw = dict(pretrained=False, num_classes=0, img_size=IMG, act_layer=None)
    if TINY:
        kw.update(dict(embed_dim=64, depth=4, num_heads=4) if which == "dino"
                  else dict(embed_dim=96, depth=4, num_heads=4))
    how = f"timm.create_model({mid!r}, pretrained=False, num_classes=0, img_size=224, act_layer=None)"
    with torch.device(DEVICE):
        try:
            m = timm.create_model(mid, **kw)
        except Exception as e:  # an unknown pretrained tag, or act_layer=None refused
            log(f"create_model({mid}) failed ({e!r}); retrying without act_layer / tag")
            try:
                kw.pop("act_layer")
                m = timm.create_model(mid, **kw)
                how += " [act_layer dropped]"
            except Exception:
                m = timm.create_model(mid.split(".")[0], **kw)
                how += " [pretrained tag dropped]"
    m = m.to(device=DEVICE, dtype=torch.bfloat16).eval()
    for p in m.parameters():
        p.requires_grad_(False)
    return m, how


def tower_features(m, x, k):
    """OpenVLA's featurizer: get_intermediate_layers(x, n={k}) -> [B, 256, D], no norm."""
    try:
        out = m.get_intermediate_layers(x, n=[k], reshape=False, return_prefix_tokens=False,
                                        norm=False)
        feat = out[0]
    except TypeError:
        out = m.get_intermediate_layers(x, n=[k])
        feat = out[0]
    if isinstance(feat, (tuple, list)):
        feat = feat[0]
    return feat


def make_projector(torch, fused_dim, llm_dim):
    nn = torch.nn

    class FusedGeluMLPProjector(nn.Module):
        def __init__(self):
            super().__init__()
            self.fc1 = nn.Linear(fused_dim, 4 * fused_dim, bias=True)
            self.fc2 = nn.Linear(4 * fused_dim, llm_dim, bias=True)
            self.fc3 = nn.Linear(llm_dim, llm_dim, bias=True)
            self.act_fn1 = nn.GELU()
            self.act_fn2 = nn.GELU()

        def forward(self, x):
            return self.fc3(self.act_fn2(self.fc2(self.act_fn1(self.fc1(x)))))

    with torch.device(DEVICE):
        p = FusedGeluMLPProjector()
    return p.to(device=DEVICE, dtype=torch.bfloat16).eval()


def build_llm(torch, transformers):
    """LlamaForCausalLM with the openvla-7b text config, bf16 weights initialised on the GPU."""
    if TINY:
        cfg = transformers.LlamaConfig(vocab_size=VOCAB, pad_token_id=PAD_ID, hidden_size=128,
                                       intermediate_size=344, num_hidden_layers=2,
                                       num_attention_heads=4, num_key_value_heads=4)
    else:
        cfg = transformers.LlamaConfig(vocab_size=VOCAB, pad_token_id=PAD_ID)
    for setter in (lambda: setattr(cfg, "_attn_implementation", "sdpa"),
                   lambda: setattr(cfg, "attn_implementation", "sdpa")):
        try:
            setter()
            break
        except Exception:
            pass
    cls = transformers.LlamaForCausalLM
    model, how = None, None
    old_dtype = torch.get_default_dtype()
    torch.set_default_dtype(torch.bfloat16)
    try:
        with torch.device(DEVICE):
            for kw_name in ("dtype", "torch_dtype"):
                try:
                    model = cls._from_config(cfg, **{kw_name: torch.bfloat16},
                                             attn_implementation="sdpa")
                    how = f"LlamaForCausalLM._from_config(cfg, {kw_name}=bf16, attn_implementation='sdpa') on {DEVICE}"
                    break
                except TypeError:
                    continue
                except Exception as e:
                    log(f"_from_config({kw_name}=) failed: {e!r}")
                    continue
            if model is None:
                model = cls(cfg)
                how = f"LlamaForCausalLM(cfg) on {DEVICE}, default dtype bf16"
    finally:
        torch.set_default_dtype(old_dtype)
    model = model.to(device=DEVICE, dtype=torch.bfloat16).eval()
    for p in model.parameters():
        p.requires_grad_(False)
    if hasattr(model, "set_attn_implementation"):
        try:
            model.set_attn_implementation("sdpa")
        except Exception as e:
            log(f"set_attn_implementation('sdpa') not applied: {e!r}")
    attn = getattr(model.config, "_attn_implementation", None)
    return model, how, attn


# ---------------------------------------------------------------------------- timing ----

def make_timer_class(transformers, torch):
    try:
        from transformers import StoppingCriteria
    except Exception:  # very old or moved
        from transformers.generation.stopping_criteria import StoppingCriteria

    class TokenTimer(StoppingCriteria):
        """Stamps a synchronised time each time generate has produced a token; never stops."""

        def __init__(self):
            self.times = []

        def __call__(self, input_ids, scores, **kwargs):
            sync()
            self.times.append(time.perf_counter())
            return torch.zeros((input_ids.shape[0],), dtype=torch.bool, device=input_ids.device)

    return TokenTimer


def run_config(ctx, mode, B, steps, warmup):
    torch = ctx["torch"]
    transformers = ctx["transformers"]
    dino, siglip, proj, llm = ctx["dino"], ctx["siglip"], ctx["proj"], ctx["llm"]
    TokenTimer = ctx["TokenTimer"]
    StoppingCriteriaList = ctx["StoppingCriteriaList"]
    kd, ks = len(dino.blocks) - 2, len(siglip.blocks) - 2
    emb_layer = llm.get_input_embeddings()
    ids = torch.tensor([PROMPT_IDS], device=DEVICE, dtype=torch.long)
    if DEVICE.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()

    def vision(pixels):
        fd = tower_features(dino, pixels[:, :3], kd)
        fs = tower_features(siglip, pixels[:, 3:], ks)
        visual = proj(torch.cat([fd, fs], dim=-1))
        text = emb_layer(ids).expand(B, -1, -1)
        return torch.cat([text[:, :1], visual, text[:, 1:]], dim=1)

    gen_kwargs = dict(max_new_tokens=ACTION_TOKENS, min_new_tokens=ACTION_TOKENS, do_sample=False,
                      num_beams=1, use_cache=True, pad_token_id=PAD_ID,
                      return_dict_in_generate=True)
    if mode == "static":
        gen_kwargs["cache_implementation"] = "static"

    rec = {k: [] for k in ("vision", "prefill", "decode_total", "generate", "step")}
    passes = [[] for _ in range(ACTION_TOKENS - 1)]
    tokens0 = None
    cache_class = None
    first_tokens = None
    gen = torch.Generator(device=DEVICE)
    gen.manual_seed(1234)
    for it in range(warmup + steps):
        pixels = torch.randn((B, 6, IMG, IMG), device=DEVICE, dtype=torch.bfloat16, generator=gen)
        mask = torch.ones((B, len(PROMPT_IDS) + NUM_PATCHES), device=DEVICE, dtype=torch.long)
        timer = TokenTimer()
        sync()
        t0 = time.perf_counter()
        with torch.inference_mode():
            embeds = vision(pixels)
            sync()
            t1 = time.perf_counter()
            out = llm.generate(inputs_embeds=embeds, attention_mask=mask,
                               stopping_criteria=StoppingCriteriaList([timer]), **gen_kwargs)
            sync()
            t2 = time.perf_counter()
        seq = out.sequences if hasattr(out, "sequences") else out
        cache_class = type(getattr(out, "past_key_values", None)).__name__
        new = seq[:, -ACTION_TOKENS:]
        if seq.shape[1] not in (ACTION_TOKENS, ACTION_TOKENS + embeds.shape[1]):
            log(f"warning: generate returned {tuple(seq.shape)} ids")
        tokens0 = new[0].tolist()
        if it == 0:
            first_tokens = new[0].tolist()  # same pixels (seeded) in every configuration
        ms = lambda a, b: (b - a) * 1e3  # noqa: E731
        label = "warmup" if it < warmup else "timed"
        log(f"  {mode} B={B} {label} {it}: step {ms(t0, t2):.1f} ms (vision {ms(t0, t1):.1f}, "
            f"generate {ms(t1, t2):.1f}, {len(timer.times)} token stamps)")
        if it < warmup:
            continue
        rec["vision"].append(ms(t0, t1))
        rec["generate"].append(ms(t1, t2))
        rec["step"].append(ms(t0, t2))
        if len(timer.times) >= ACTION_TOKENS:
            rec["prefill"].append(ms(t1, timer.times[0]))
            rec["decode_total"].append(ms(timer.times[0], timer.times[ACTION_TOKENS - 1]))
            for k in range(ACTION_TOKENS - 1):
                passes[k].append(ms(timer.times[k], timer.times[k + 1]))
    step = summary(rec["step"])
    result = {
        "mode": mode,
        "cache_implementation": "static" if mode == "static" else "dynamic (default)",
        "cache_class": cache_class,
        "batch": B,
        "steps": steps,
        "warmup": warmup,
        "prompt_length": len(PROMPT_IDS) + NUM_PATCHES,
        "step_ms": step,
        "stages_ms": {
            "vision_and_projector": summary(rec["vision"]),
            "prefill": summary(rec["prefill"]),
            "decode_total": summary(rec["decode_total"]),
            "decode_passes": [dict(summary(p) or {}, **{"pass": k + 1}) for k, p in enumerate(passes)],
            "generate_llm_only": summary(rec["generate"]),
        },
        "actions_per_s": (B * 1e3 / step["p50"]) if step else None,
        "peak_memory_allocated_bytes": (torch.cuda.max_memory_allocated()
                                        if DEVICE.startswith("cuda") else None),
        "session0_tokens": tokens0,
        "first_step_session0_tokens": first_tokens,
        "stage_note": "prefill = generate start to the first token (prefill + first argmax + "
                      "generate's set-up); decode passes from the per-token stamps",
    }
    return result


# ------------------------------------------------------------------------------ main ----

def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--json", default="torch_anchor.json")
    ap.add_argument("--batch", default="1,8,16,32")
    ap.add_argument("--modes", default="dynamic,static")
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--static-warmup", type=int, default=3,
                    help="warmup steps with the static cache (compilation and graph capture)")
    ap.add_argument("--time-budget", type=float, default=300.0,
                    help="seconds; configurations not started within it are skipped")
    ap.add_argument("--device", default="cuda", help="cuda (default) or cpu for a smoke run")
    ap.add_argument("--tiny", action="store_true", help="small shapes (smoke runs)")
    args = ap.parse_args(argv)
    global DEVICE, TINY
    DEVICE, TINY = args.device, args.tiny
    t_start = time.perf_counter()
    batches = [int(b) for b in args.batch.split(",") if b]
    modes = [m for m in args.modes.split(",") if m]

    doc = {
        "tool": "torch_anchor",
        "schema": 1,
        "date": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "command": " ".join([os.path.basename(sys.executable)] + sys.argv),
        "python": platform.python_version(),
        "runs": [],
        "errors": [],
    }

    def write():
        tmp = args.json + ".tmp"
        with open(tmp, "w") as f:
            json.dump(doc, f, indent=2)
        os.replace(tmp, args.json)

    try:
        import torch
        import timm
        import transformers
    except Exception as e:
        doc["errors"].append(f"import: {e!r}")
        write()
        log(f"cannot import torch/timm/transformers: {e!r}")
        return 1
    doc["versions"] = {"torch": torch.__version__, "timm": timm.__version__,
                       "transformers": transformers.__version__,
                       "cuda": getattr(torch.version, "cuda", None)}
    if DEVICE.startswith("cuda"):
        if not torch.cuda.is_available():
            doc["errors"].append("CUDA is not available")
            write()
            log("CUDA is not available")
            return 1
        doc["card"] = torch.cuda.get_device_name(0)
        doc["card_memory_bytes"] = torch.cuda.get_device_properties(0).total_memory
    else:
        doc["card"] = "cpu"
    doc["tiny"] = TINY
    log(f"{doc['card']}, torch {torch.__version__}, timm {timm.__version__}, "
        f"transformers {transformers.__version__}")

    t0 = time.perf_counter()
    torch.manual_seed(0)
    dino, how_d = build_tower(torch, timm, "dino")
    siglip, how_s = build_tower(torch, timm, "siglip")
    fused = dino.embed_dim + siglip.embed_dim
    llm, how_l, attn = build_llm(torch, transformers)
    proj = make_projector(torch, fused, llm.config.hidden_size)
    sync()
    nparams = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
    doc["model"] = {
        "dino": how_d, "siglip": how_s, "llm": how_l, "llm_attn_implementation": attn,
        "dino_blocks": len(dino.blocks), "dino_taken_block": len(dino.blocks) - 2,
        "siglip_blocks": len(siglip.blocks), "siglip_taken_block": len(siglip.blocks) - 2,
        "fused_dim": fused,
        "params": {"dino": nparams(dino), "siglip": nparams(siglip), "projector": nparams(proj),
                   "llm": nparams(llm)},
        "dtype": str(next(llm.parameters()).dtype),
        "build_s": time.perf_counter() - t0,
        "note": "random weights (timm / transformers default init) made on the device; timm's "
                "get_intermediate_layers runs every block of each tower",
    }
    log(f"models built in {doc['model']['build_s']:.1f} s; LLM attention {attn}; "
        f"params {doc['model']['params']}")
    write()

    try:
        from transformers import StoppingCriteriaList
    except Exception:
        from transformers.generation.stopping_criteria import StoppingCriteriaList
    ctx = dict(torch=torch, transformers=transformers, dino=dino, siglip=siglip, proj=proj,
               llm=llm, TokenTimer=make_timer_class(transformers, torch),
               StoppingCriteriaList=StoppingCriteriaList)

    # Order: the batch-1 numbers of both modes first (the headline comparison), then the
    # dynamic cache at every batch, then the static cache at the larger batches.
    order = []
    for m in modes:
        if 1 in batches:
            order.append((m, 1))
    for m in modes:
        for b in batches:
            if (m, b) not in order:
                order.append((m, b))
    for mode, B in order:
        elapsed = time.perf_counter() - t_start
        if elapsed > args.time_budget:
            doc["runs"].append({"mode": mode, "batch": B,
                                "skipped": f"time budget of {args.time_budget:.0f} s spent "
                                           f"({elapsed:.0f} s)"})
            write()
            continue
        warm = args.static_warmup if mode == "static" else args.warmup
        log(f"{mode} cache, batch {B} ({elapsed:.0f} s elapsed)")
        t_cfg = time.perf_counter()
        try:
            r = run_config(ctx, mode, B, args.steps, warm)
            r["wall_s"] = time.perf_counter() - t_cfg
            doc["runs"].append(r)
            s = r["step_ms"]
            log(f"{mode} B={B}: step p50 {s['p50']:.1f} ms, generate p50 "
                f"{r['stages_ms']['generate_llm_only']['p50']:.1f} ms, vision p50 "
                f"{r['stages_ms']['vision_and_projector']['p50']:.1f} ms")
        except Exception as e:
            doc["runs"].append({"mode": mode, "batch": B, "error": repr(e),
                                "traceback": traceback.format_exc()[-4000:]})
            log(f"{mode} B={B} failed: {e!r}")
            if DEVICE.startswith("cuda"):
                torch.cuda.empty_cache()
        write()

    # The static cache must give the dynamic cache's tokens on the same (seeded) first input.
    by = {(r.get("mode"), r.get("batch")): r for r in doc["runs"] if r.get("first_step_session0_tokens")}
    for (mode, B), r in by.items():
        d = by.get(("dynamic", B))
        if mode != "dynamic" and d is not None:
            r["first_step_tokens_equal_dynamic"] = (r["first_step_session0_tokens"]
                                                    == d["first_step_session0_tokens"])

    # Final table.
    print(f"{'mode':8} {'batch':>5} {'step_p50':>9} {'vision':>8} {'prefill':>8} "
          f"{'decode':>8} {'generate':>9} {'act/s':>7}")
    for r in doc["runs"]:
        if "step_ms" not in r or not r["step_ms"]:
            print(f"{r['mode']:8} {r['batch']:>5} {r.get('error') or r.get('skipped')}")
            continue
        st = r["stages_ms"]
        g = lambda k: (st[k] or {}).get("p50", float("nan"))  # noqa: E731
        print(f"{r['mode']:8} {r['batch']:>5} {r['step_ms']['p50']:9.1f} {g('vision_and_projector'):8.1f} "
              f"{g('prefill'):8.1f} {g('decode_total'):8.1f} {g('generate_llm_only'):9.1f} "
              f"{r['actions_per_s']:7.1f}")
    doc["wall_s"] = time.perf_counter() - t_start
    write()
    return 0 if not any("error" in r for r in doc["runs"]) else 1


if __name__ == "__main__":
    sys.exit(main())
