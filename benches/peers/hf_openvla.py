#!/usr/bin/env python3
"""HF peer benchmark for OpenVLA-7B: the same work as `vla-bench`, done by the stock HF stack.

Builds OpenVLA-7B's compute graph with RANDOM weights (nothing is downloaded):

  * DINOv2 ViT-L/14-reg4 and SigLIP So400m/14, both timm models at 224 px, num_classes=0;
  * the fused GELU MLP projector, 2176 -> 8704 -> 4096 -> 4096;
  * LlamaForCausalLM with the OpenVLA-7B LLaMA-2 config (vocab 32064, rms eps 1e-6, 2048 positions, pad 32000);

then times one action: both towers, the projector, the multimodal embedding splice
(BOS + 256 image embeddings + text), and greedy `generate` of exactly 7 new tokens. Each mode is
timed end to end and per phase (towers+projector, one 280-token prefill forward, one decode step).

Towers: by default each tower runs `get_intermediate_layers(x, n={len(blocks) - 2})` (`--tower-path
intermediate`), which is the call OpenVLA's vision backbone makes: it keeps the output of the
second-to-last block and no final norm. timm still runs the last block and throws its output away, as the
reference does. `--tower-path truncate` instead runs patch-embed, pos-embed and blocks[:-1] only (no last
block, no norm, no pooling head), which is the minimum work; the two give the same features (checked at
start-up, see `tower_paths_max_abs_diff` in the JSON).

Prints a human summary to stderr and one JSON object to stdout, or to --json PATH (rewritten after each
mode so that a run cut short still leaves what it measured).
"""

import argparse
import contextlib
import datetime
import functools
import inspect
import json
import math
import os
import platform
import statistics
import sys
import time
import traceback

import torch
import torch.nn as nn

import timm
import transformers
from transformers import LlamaConfig, LlamaForCausalLM

# OpenVLA-7B constants (see configs/openvla-7b.json and the inference spec).
DINO_ID = "vit_large_patch14_reg4_dinov2.lvd142m"
SIGLIP_ID = "vit_so400m_patch14_siglip_224"
IMG = 224
N_PATCHES = 256
BOS, EOS, PAD = 1, 2, 32000
LAST_PROMPT_TOKEN = 29871  # the prompt always ends with this id
N_ACTION_TOKENS = 7
DEFAULT_TEXT_TOKENS = 23  # 1 BOS + 256 patches + 23 = 280 prefill positions

FULL_LLM = dict(
    vocab_size=32064, hidden_size=4096, intermediate_size=11008, num_hidden_layers=32,
    num_attention_heads=32, num_key_value_heads=32, hidden_act="silu", max_position_embeddings=2048,
    rms_norm_eps=1e-6, rope_theta=10000.0, attention_bias=False, tie_word_embeddings=False,
    bos_token_id=BOS, eos_token_id=EOS, pad_token_id=PAD,
)
TINY_LLM = dict(FULL_LLM, hidden_size=128, intermediate_size=352, num_hidden_layers=2,
                num_attention_heads=4, num_key_value_heads=4)

# Exact counts from the real checkpoint (timm 0.9.16 / transformers 4.40.1 classes).
EXPECTED_PARAMS = {
    "dino_full": 303_230_976, "dino_used": 290_630_656,
    "siglip_full": 427_680_704, "siglip_used": 397_200_544,
    "projector": 71_385_600, "llm": 6_738_939_904, "total": 7_541_237_184,
}

ALL_MODES = ("sdpa", "eager", "static", "static-compile")


def log(*a):
    print(*a, file=sys.stderr, flush=True)


def err_str(e):
    s = f"{type(e).__name__}: {e}"
    return s if len(s) < 2000 else s[:2000] + " ..."


# --------------------------------------------------------------------------------------------------
# Model construction


def make_towers(tiny):
    """The two timm towers, as OpenVLA creates them (pretrained=False here)."""
    if tiny:
        from timm.models.vision_transformer import VisionTransformer
        dino = VisionTransformer(img_size=IMG, patch_size=14, embed_dim=64, depth=3, num_heads=2,
                                 num_classes=0, reg_tokens=4, no_embed_class=True, init_values=1e-5)
        siglip = VisionTransformer(img_size=IMG, patch_size=14, embed_dim=96, depth=3, num_heads=2,
                                   num_classes=0, class_token=False, global_pool="map")
    else:
        dino = timm.create_model(DINO_ID, pretrained=False, num_classes=0, img_size=IMG)
        siglip = timm.create_model(SIGLIP_ID, pretrained=False, num_classes=0, img_size=IMG)
    return dino, siglip


class Projector(nn.Module):
    """OpenVLA's `fused-gelu-mlp` projector: fc1 -> GELU -> fc2 -> GELU -> fc3."""

    def __init__(self, vision_dim, llm_dim):
        super().__init__()
        self.fc1 = nn.Linear(vision_dim, 4 * vision_dim)
        self.fc2 = nn.Linear(4 * vision_dim, llm_dim)
        self.fc3 = nn.Linear(llm_dim, llm_dim)
        self.act = nn.GELU()

    def forward(self, x):
        return self.fc3(self.act(self.fc2(self.act(self.fc1(x)))))


def tower_features(m, x, path):
    """Patch features of the second-to-last block, prefix tokens dropped, no final norm."""
    if path == "intermediate":
        return m.get_intermediate_layers(x, n={len(m.blocks) - 2})[0]
    # "truncate": the same computation, without the last block that the reference discards.
    x = m.patch_embed(x)
    x = m._pos_embed(x)
    x = m.patch_drop(x)
    x = m.norm_pre(x)
    for blk in list(m.blocks)[:-1]:
        x = blk(x)
    return x[:, m.num_prefix_tokens:]


class VisionProjector(nn.Module):
    def __init__(self, dino, siglip, llm_dim, path):
        super().__init__()
        self.dino, self.siglip, self.path = dino, siglip, path
        self.projector = Projector(dino.embed_dim + siglip.embed_dim, llm_dim)

    def forward(self, pixel_values):
        # OpenVLA stacks both towers' inputs into 6 channels: [:3] DINOv2, [3:] SigLIP.
        a = tower_features(self.dino, pixel_values[:, :3], self.path)
        b = tower_features(self.siglip, pixel_values[:, 3:], self.path)
        return self.projector(torch.cat([a, b], dim=2))


@contextlib.contextmanager
def default_dtype(dtype):
    old = torch.get_default_dtype()
    torch.set_default_dtype(dtype)
    try:
        yield
    finally:
        torch.set_default_dtype(old)


def llm_config(tiny, attn):
    kw = dict(TINY_LLM if tiny else FULL_LLM)
    try:
        return LlamaConfig(attn_implementation=attn, **kw)
    except TypeError:
        cfg = LlamaConfig(**kw)
        cfg._attn_implementation = attn
        return cfg


def count(m):
    return sum(p.numel() for p in m.parameters())


def tower_used_params(m):
    """Parameters the second-to-last-block output depends on (no last block, norm, pool or head)."""
    unused = count(m.blocks[-1])
    for name in ("norm", "fc_norm", "attn_pool", "head"):
        sub = getattr(m, name, None)
        if isinstance(sub, nn.Module):
            unused += count(sub)
    return count(m) - unused


# --------------------------------------------------------------------------------------------------
# Attention implementation switching and static caches, across transformers versions


def set_attn(llm, impl):
    """Switch the attention implementation in place; returns what the model now reports."""
    done = False
    if hasattr(llm, "set_attn_implementation"):
        try:
            llm.set_attn_implementation(impl)
            done = True
        except Exception:
            done = False
    if not done:
        llm.config._attn_implementation = impl
        try:  # transformers < 4.48 picks a per-layer attention class at construction time
            from transformers.models.llama import modeling_llama as ml
            classes = getattr(ml, "LLAMA_ATTENTION_CLASSES", None)
            if classes and impl in classes:
                for layer in llm.model.layers:
                    layer.self_attn.__class__ = classes[impl]
        except Exception:
            pass
    return {"config": getattr(llm.config, "_attn_implementation", None),
            "layer_class": type(llm.model.layers[0].self_attn).__name__}


class StaticKV:
    """A static KV cache for direct forward calls (phase timings), for old and new transformers."""

    def __init__(self, llm, max_len, device, dtype):
        self.llm = llm
        self.legacy = callable(getattr(llm, "_setup_cache", None))  # transformers <= ~4.41: per-layer caches
        if self.legacy:
            from transformers import StaticCache
            llm._setup_cache(StaticCache, max_batch_size=1, max_cache_len=max_len)
            self.cache = None
            return
        from transformers import StaticCache
        params = inspect.signature(StaticCache.__init__).parameters
        want = {"config": llm.config, "max_cache_len": max_len, "max_batch_size": 1, "batch_size": 1,
                "device": device, "dtype": dtype}
        kwargs = {k: v for k, v in want.items() if k in params}
        if "max_batch_size" in kwargs and "batch_size" in kwargs:
            kwargs.pop("max_batch_size")
        self.cache = StaticCache(**kwargs)

    def reset(self):
        if self.cache is not None and hasattr(self.cache, "reset"):
            self.cache.reset()

    def close(self):
        if self.legacy and callable(getattr(self.llm, "_reset_cache", None)):
            self.llm._reset_cache()


# --------------------------------------------------------------------------------------------------
# Timing


class Timer:
    def __init__(self, device):
        self.cuda = device.type == "cuda"

    def sync(self):
        if self.cuda:
            torch.cuda.synchronize()

    def __call__(self, fn):
        self.sync()
        t0 = time.perf_counter()
        r = fn()
        self.sync()
        return (time.perf_counter() - t0) * 1e3, r


def summarize(ms):
    s = sorted(ms)
    n = len(s)
    return {"median_ms": round(statistics.median(s), 3),
            "p90_ms": round(s[max(0, math.ceil(0.9 * n) - 1)], 3),
            "mean_ms": round(statistics.fmean(s), 3), "min_ms": round(s[0], 3),
            "max_ms": round(s[-1], 3), "runs": n}


def mark_step():
    f = getattr(getattr(torch, "compiler", None), "cudagraph_mark_step_begin", None)
    if f is not None:
        f()


class Bench:
    def __init__(self, args, device, dtype):
        self.args, self.device, self.dtype = args, device, dtype
        self.timer = Timer(device)
        tiny = args.tiny
        t0 = time.perf_counter()
        with torch.device(device), default_dtype(dtype):
            dino, siglip = make_towers(tiny)
            self.llm = LlamaForCausalLM(llm_config(tiny, "sdpa"))
            self.vision = VisionProjector(dino, siglip, self.llm.config.hidden_size, args.tower_path)
        self.vision.to(device=device, dtype=dtype).eval()
        if next(self.llm.parameters()).dtype != dtype or next(self.llm.parameters()).device != device:
            self.llm.to(device=device, dtype=dtype)
        self.llm.eval()
        self.build_s = time.perf_counter() - t0

        g = torch.Generator(device="cpu").manual_seed(0)
        self.pixel_values = torch.randn(1, 6, IMG, IMG, generator=g).to(device=device, dtype=dtype)
        text = torch.randint(3, 32000, (args.text_tokens,), generator=g)
        text[-1] = LAST_PROMPT_TOKEN
        # Prompt ids as OpenVLA tokenizes them: BOS + text (the image goes after BOS).
        self.prompt_ids = torch.cat([torch.tensor([BOS]), text]).unsqueeze(0).to(device)
        # ids aligned with the 280 multimodal positions, PAD standing in for the image slots.
        self.mm_ids = torch.cat([torch.tensor([BOS]), torch.full((N_PATCHES,), PAD), text]).unsqueeze(0).to(device)
        self.seq_len = self.mm_ids.shape[1]
        self.attention_mask = torch.ones_like(self.mm_ids)
        self.orig_forward = None

    # -- the pieces of one action ----------------------------------------------------------------

    def multimodal_embeds(self):
        patches = self.vision(self.pixel_values)
        tok = self.llm.get_input_embeddings()(self.prompt_ids)
        return torch.cat([tok[:, :1], patches, tok[:, 1:]], dim=1)

    def generate(self, embeds, extra):
        out = self.llm.generate(
            input_ids=self.mm_ids, inputs_embeds=embeds, attention_mask=self.attention_mask,
            max_new_tokens=N_ACTION_TOKENS, min_new_tokens=N_ACTION_TOKENS, do_sample=False, num_beams=1,
            pad_token_id=PAD, eos_token_id=EOS, bos_token_id=BOS, use_cache=True, **extra)
        return out[:, -N_ACTION_TOKENS:]

    def action(self, extra):
        return self.generate(self.multimodal_embeds(), extra)

    def repeat(self, fn, warmup, runs):
        for _ in range(warmup):
            self.timer(fn)
        return [self.timer(fn)[0] for _ in range(runs)]

    # -- phases ----------------------------------------------------------------------------------

    def phase_vision(self):
        ms = self.repeat(lambda: self.vision(self.pixel_values), self.args.warmup, self.args.runs)
        return summarize(ms)

    def phases_llm(self, static):
        """One prefill over the 280 embeddings and one decode step, timed separately."""
        args = self.args
        embeds = self.multimodal_embeds()
        T = self.seq_len
        fwd_params = inspect.signature(type(self.llm).forward).parameters
        pass_pos = "cache_position" in fwd_params or not static
        kv = StaticKV(self.llm, T + N_ACTION_TOKENS, self.device, self.dtype) if static else None
        pos_pre = torch.arange(T, device=self.device)
        pos_dec = torch.tensor([T], device=self.device)

        def prefill():
            mark_step()
            kw = dict(inputs_embeds=embeds, use_cache=True, return_dict=True)
            if static:
                if kv.cache is not None:
                    kw["past_key_values"] = kv.cache
                if pass_pos:
                    kw.update(cache_position=pos_pre, position_ids=pos_pre.unsqueeze(0))
            out = self.llm(**kw)
            return out.logits[:, -1].argmax(-1, keepdim=True), out.past_key_values

        def decode(tok, past):
            mark_step()
            kw = dict(input_ids=tok, use_cache=True, return_dict=True)
            if static:
                if kv.cache is not None:
                    kw["past_key_values"] = kv.cache
                if pass_pos:
                    kw.update(cache_position=pos_dec, position_ids=pos_dec.unsqueeze(0))
            else:
                kw["past_key_values"] = past
            out = self.llm(**kw)
            return out.logits[:, -1].argmax(-1)

        pre, dec = [], []
        try:
            for i in range(args.warmup + args.runs):
                if static:
                    kv.reset()
                t_pre, (tok, past) = self.timer(prefill)
                t_dec, _ = self.timer(lambda: decode(tok, past))
                if i >= args.warmup:
                    pre.append(t_pre)
                    dec.append(t_dec)
        finally:
            if kv is not None:
                kv.close()
        return {"prefill": summarize(pre), "decode_step": summarize(dec)}

    # -- modes -----------------------------------------------------------------------------------

    def legacy_static(self, on):
        """transformers <= ~4.41 only: keep one set of per-layer static caches across `generate` calls.

        Those versions build new StaticCache objects in every `generate` (`_setup_cache`) and set the
        layers' caches to None afterwards (`_reset_cache`); the new objects make torch.compile recompile on
        every call, and the None left behind breaks later dynamic-cache calls. Newer versions reuse their
        cache, which is what this emulates. Off: the layers' cache attributes are removed again.
        """
        llm = self.llm
        if not callable(getattr(type(llm), "_setup_cache", None)):
            return
        if on:
            store = {}
            orig = type(llm)._setup_cache

            def setup(cache_cls, max_batch_size, max_cache_len=None):
                key = (cache_cls, max_batch_size, max_cache_len)
                if key not in store:
                    orig(llm, cache_cls, max_batch_size, max_cache_len)
                    store[key] = [layer.self_attn.past_key_value for layer in llm.model.layers]
                    return
                for layer, c in zip(llm.model.layers, store[key]):
                    for t in (getattr(c, "key_cache", None), getattr(c, "value_cache", None)):
                        if isinstance(t, torch.Tensor):
                            t.zero_()
                    layer.self_attn.past_key_value = c

            orig_prep = llm.prepare_inputs_for_generation

            @functools.wraps(orig_prep)
            def prep(input_ids, **kw):
                # Those versions feed input_ids, not inputs_embeds, to the first step when the cache is
                # static; use the embeddings there, as newer versions do.
                out = orig_prep(input_ids, **kw)
                emb, cp = kw.get("inputs_embeds"), out.get("cache_position")
                if emb is not None and cp is not None and cp.shape[0] == emb.shape[1] and "input_ids" in out:
                    out.pop("input_ids")
                    out["inputs_embeds"] = emb
                return out

            llm._setup_cache = setup
            llm._reset_cache = lambda: None
            llm.prepare_inputs_for_generation = prep
        else:
            for name in ("_setup_cache", "_reset_cache", "prepare_inputs_for_generation"):
                llm.__dict__.pop(name, None)
            for layer in llm.model.layers:
                layer.self_attn.__dict__.pop("past_key_value", None)

    def restore_forward(self):
        if "forward" in self.llm.__dict__:
            del self.llm.forward
        try:
            torch._dynamo.reset()
        except Exception:
            pass

    def run_mode(self, mode):
        args = self.args
        res = {"mode": mode}
        attn = "eager" if mode == "eager" else "sdpa"
        res["attn_implementation"] = set_attn(self.llm, attn)
        extra = {}
        static = mode in ("static", "static-compile")
        if static:
            extra["cache_implementation"] = "static"
            self.legacy_static(True)
        if mode == "static-compile":
            gc_fields = transformers.GenerationConfig().to_dict()
            if "disable_compile" in gc_fields:
                extra["disable_compile"] = True  # our own torch.compile below, not HF's automatic one
            res["compile"] = self.compile_and_pick(extra)
            if "chosen" not in res["compile"]:
                raise RuntimeError("no torch.compile variant worked: " + json.dumps(res["compile"]["tried"]))
        elif static and "disable_compile" in transformers.GenerationConfig().to_dict():
            extra["disable_compile"] = True  # plain static cache, no compile at all
        with torch.inference_mode():
            # Which input fed the prefill: a 280-long embedding lookup inside generate means input_ids
            # (PAD in the image slots), not our multimodal embeddings. Same cost, but say so.
            seen = []
            hook = self.llm.get_input_embeddings().register_forward_hook(
                lambda mod, inp, out: seen.append(int(inp[0].shape[-1])))
            try:
                tokens = self.generate(self.multimodal_embeds_cached, extra)
            finally:
                hook.remove()
            res["prefill_from_inputs_embeds"] = self.seq_len not in seen
            tokens = self.action(extra)
            ms = self.repeat(lambda: self.action(extra), args.warmup, args.runs)
            res.update(summarize(ms))
            gen = self.repeat(lambda: self.generate(self.multimodal_embeds_cached, extra), 1, args.runs)
            res["generate_only"] = summarize(gen)
            res["tokens"] = tokens[0].tolist()
            res["new_tokens"] = int(tokens.shape[1])
            if not args.no_phases:
                try:
                    ph = self.phases_llm(static)
                    res["phases"] = {"vision_projector": self.vision_phase, **ph}
                    res["phases"]["sum_ms"] = round(self.vision_phase["median_ms"] + ph["prefill"]["median_ms"]
                                                    + (N_ACTION_TOKENS - 1) * ph["decode_step"]["median_ms"], 3)
                except Exception as e:
                    res["phases"] = {"vision_projector": self.vision_phase, "error": err_str(e)}
        return res

    def compile_and_pick(self, extra):
        """torch.compile the LLM forward; try the variants in order, keep the first (or fastest) that works."""
        args = self.args
        tried, best = [], None
        for variant in args.compile_variants.split(","):
            if time.perf_counter() - self.t_start > args.budget_s:
                tried.append({"variant": variant, "error": "skipped: past --budget-s"})
                continue
            mode_name, _, fg = variant.partition(":")
            fullgraph = fg != "nofullgraph"
            entry = {"variant": variant, "mode": mode_name, "fullgraph": fullgraph}
            self.restore_forward()
            t0 = time.perf_counter()
            try:
                self.llm.forward = torch.compile(self.llm.forward, mode=mode_name, fullgraph=fullgraph,
                                                 dynamic=False)
                with torch.inference_mode():
                    for _ in range(2):  # compiles prefill and decode graphs (and records CUDA graphs)
                        self.timer(lambda: self.action(extra))
                entry["compile_s"] = round(time.perf_counter() - t0, 1)
                with torch.inference_mode():
                    probe = [self.timer(lambda: self.action(extra))[0] for _ in range(3)]
                entry["probe_median_ms"] = round(statistics.median(probe), 3)
                tried.append(entry)
                if best is None or entry["probe_median_ms"] < best[1]["probe_median_ms"]:
                    best = (variant, entry)
                if not args.compile_all:
                    break
            except Exception as e:
                entry["error"] = err_str(e)
                entry["compile_s"] = round(time.perf_counter() - t0, 1)
                tried.append(entry)
                log(f"  torch.compile variant {variant} failed: {entry['error'][:300]}")
        out = {"tried": tried}
        if best is not None:
            variant, entry = best
            out["chosen"] = variant
            if tried[-1]["variant"] != variant or "error" in tried[-1]:
                self.restore_forward()
                self.llm.forward = torch.compile(self.llm.forward, mode=entry["mode"],
                                                 fullgraph=entry["fullgraph"], dynamic=False)
                with torch.inference_mode():
                    for _ in range(2):
                        self.timer(lambda: self.action(extra))
        return out


# --------------------------------------------------------------------------------------------------
# Parameter counts and a shape check of the full model on the meta device


class _CpuLinspace(torch.overrides.TorchFunctionMode):
    """timm calls `.item()` on a linspace (drop-path rates) while building; keep that one on the CPU."""

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = dict(kwargs or {})
        if func is torch.linspace:
            kwargs["device"] = "cpu"
        return func(*args, **kwargs)


def meta_check(text_tokens):
    out = {}
    try:
        with torch.device("meta"), _CpuLinspace():
            dino, siglip = make_towers(tiny=False)
            proj = Projector(dino.embed_dim + siglip.embed_dim, FULL_LLM["hidden_size"])
            llm = LlamaForCausalLM(llm_config(False, "sdpa"))
        p = {"dino_full": count(dino), "dino_used": tower_used_params(dino),
             "siglip_full": count(siglip), "siglip_used": tower_used_params(siglip),
             "projector": count(proj), "llm": count(llm)}
        p["towers_projector_full"] = p["dino_full"] + p["siglip_full"] + p["projector"]
        p["towers_projector_used"] = p["dino_used"] + p["siglip_used"] + p["projector"]
        p["total"] = p["towers_projector_full"] + p["llm"]
        out["params"] = p
        out["params_match_checkpoint"] = {k: p[k] == v for k, v in EXPECTED_PARAMS.items()}
        out["llm_params_if_vocab_32000"] = p["llm"] - 2 * 64 * FULL_LLM["hidden_size"]
        try:
            with torch.no_grad():
                x = torch.empty(1, 3, IMG, IMG, device="meta")
                a = tower_features(dino, x, "intermediate")
                b = tower_features(siglip, x, "intermediate")
                a2 = tower_features(dino, x, "truncate")
                feats = torch.cat([a, b], dim=2)
                pe = proj(feats)
                T = 1 + N_PATCHES + text_tokens
                emb = torch.empty(1, T, FULL_LLM["hidden_size"], device="meta")
                shapes = {"dino": list(a.shape), "dino_truncate": list(a2.shape), "siglip": list(b.shape),
                          "fused": list(feats.shape), "projected": list(pe.shape), "prefill_len": T}
                try:
                    logits = llm(inputs_embeds=emb, use_cache=False).logits
                    shapes["llm_logits"] = list(logits.shape)
                except Exception as e:
                    shapes["llm_logits_error"] = err_str(e)
            out["shapes"] = shapes
        except Exception as e:
            out["shape_error"] = err_str(e)
    except Exception as e:
        out["error"] = err_str(e)
    return out


# --------------------------------------------------------------------------------------------------


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=20, help="timed runs per measurement (default 20)")
    ap.add_argument("--warmup", type=int, default=3, help="untimed warm-up runs (default 3)")
    ap.add_argument("--text-tokens", type=int, default=DEFAULT_TEXT_TOKENS,
                    help="prompt ids after BOS, incl. the trailing 29871 (default 23: prefill of 280)")
    ap.add_argument("--modes", default="sdpa,eager,static-compile",
                    help=f"comma list from {','.join(ALL_MODES)} (default sdpa,eager,static-compile)")
    ap.add_argument("--compile-variants",
                    default="reduce-overhead,reduce-overhead:nofullgraph,max-autotune-no-cudagraphs",
                    help="torch.compile modes for static-compile, tried in order; append ':nofullgraph' "
                         "to allow graph breaks (default reduce-overhead, then reduce-overhead:nofullgraph, then "
                         "max-autotune-no-cudagraphs)")
    ap.add_argument("--compile-all", action="store_true",
                    help="time every compile variant and keep the fastest (default: first that works)")
    ap.add_argument("--tower-path", choices=("intermediate", "truncate"), default="intermediate",
                    help="intermediate: timm get_intermediate_layers as OpenVLA calls it (runs the last "
                         "block too); truncate: stop after blocks[:-1] (default intermediate)")
    ap.add_argument("--tiny", action="store_true", help="tiny towers and a 2-layer LLM, for smoke tests")
    ap.add_argument("--device", choices=("cuda", "cpu"), default="cuda")
    ap.add_argument("--dtype", choices=("bf16", "f32"), default="bf16")
    ap.add_argument("--json", metavar="PATH", help="write the JSON here instead of stdout")
    ap.add_argument("--no-phases", action="store_true", help="skip the per-phase timings")
    ap.add_argument("--no-meta-check", action="store_true", help="skip the full-size meta-device check")
    ap.add_argument("--budget-s", type=float, default=540.0,
                    help="skip modes that would start after this many seconds (default 540)")
    args = ap.parse_args()
    t_start = time.perf_counter()

    if args.runs < 1 or args.warmup < 0 or args.text_tokens < 1:
        ap.error("--runs must be >= 1, --warmup >= 0 and --text-tokens >= 1")
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    for m in modes:
        if m not in ALL_MODES:
            ap.error(f"unknown mode {m!r}; choose from {', '.join(ALL_MODES)}")
    if args.device == "cuda" and not torch.cuda.is_available():
        ap.error("--device cuda but torch.cuda.is_available() is False (use --device cpu)")
    try:
        transformers.logging.set_verbosity_error()
    except Exception:
        pass

    device = torch.device(args.device)
    try:  # prefill and decode shapes, phases and generate: allow more than the default 8 graphs
        torch._dynamo.config.cache_size_limit = max(64, torch._dynamo.config.cache_size_limit)
        if hasattr(torch._dynamo.config, "accumulated_cache_size_limit"):
            torch._dynamo.config.accumulated_cache_size_limit = max(
                512, torch._dynamo.config.accumulated_cache_size_limit)
    except Exception:
        pass
    dtype = {"bf16": torch.bfloat16, "f32": torch.float32}[args.dtype]
    report = {
        "bench": "hf_openvla",
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "versions": {"python": platform.python_version(), "torch": torch.__version__,
                     "transformers": transformers.__version__, "timm": timm.__version__,
                     "cuda": torch.version.cuda},
        "device": args.device,
        "gpu": torch.cuda.get_device_name() if args.device == "cuda" else None,
        "dtype": args.dtype, "tiny": args.tiny, "tower_path": args.tower_path,
        "runs": args.runs, "warmup": args.warmup,
        "shapes": {"image": [1, 6, IMG, IMG], "patches": N_PATCHES, "text_tokens": args.text_tokens,
                   "prefill_len": 1 + N_PATCHES + args.text_tokens, "new_tokens": N_ACTION_TOKENS},
        "modes": [],
    }

    def emit(final=False):
        text = json.dumps(report, indent=1)
        if args.json:
            d = os.path.dirname(os.path.abspath(args.json))
            os.makedirs(d, exist_ok=True)
            tmp = args.json + ".tmp"
            with open(tmp, "w") as f:
                f.write(text + "\n")
            os.replace(tmp, args.json)
        elif final:
            print(text, flush=True)

    if not args.no_meta_check:
        report["full_model_meta"] = meta_check(args.text_tokens)
        p = report["full_model_meta"].get("params")
        if p:
            log(f"full config params: LLM {p['llm']:,}, towers+projector {p['towers_projector_full']:,} "
                f"({p['towers_projector_used']:,} used), total {p['total']:,}")

    torch.manual_seed(0)
    bench = Bench(args, device, dtype)
    bench.t_start = t_start
    report["build_s"] = round(bench.build_s, 1)
    report["params"] = {"vision_projector": count(bench.vision), "llm": count(bench.llm)}
    report["shapes"]["prefill_len"] = bench.seq_len
    log(f"built in {bench.build_s:.1f} s: vision+projector {report['params']['vision_projector']:,} params, "
        f"LLM {report['params']['llm']:,} params, prefill {bench.seq_len}, {args.device} {args.dtype}")

    with torch.inference_mode():
        # Both tower paths must give the same features.
        try:
            x = bench.pixel_values[:, :3]
            a = tower_features(bench.vision.dino, x, "intermediate")
            b = tower_features(bench.vision.dino, x, "truncate")
            report["tower_paths_max_abs_diff"] = float((a.float() - b.float()).abs().max())
        except Exception as e:
            report["tower_paths_max_abs_diff"] = err_str(e)
        bench.multimodal_embeds_cached = bench.multimodal_embeds()
        try:
            bench.vision_phase = bench.phase_vision()
        except Exception as e:
            bench.vision_phase = {"error": err_str(e)}
    report["vision_projector"] = bench.vision_phase
    emit()

    for mode in modes:
        elapsed = time.perf_counter() - t_start
        if elapsed > args.budget_s:
            report["modes"].append({"mode": mode, "error": f"skipped: {elapsed:.0f} s > --budget-s"})
            continue
        log(f"mode {mode} ...")
        t0 = time.perf_counter()
        try:
            res = bench.run_mode(mode)
        except Exception as e:
            res = {"mode": mode, "error": err_str(e)}
            if os.environ.get("HF_OPENVLA_TRACEBACK"):
                traceback.print_exc()
        finally:
            bench.restore_forward()
            bench.legacy_static(False)
            if args.device == "cuda":
                torch.cuda.empty_cache()
        res["wall_s"] = round(time.perf_counter() - t0, 1)
        report["modes"].append(res)
        emit()

    ok = [r for r in report["modes"] if "tokens" in r]
    if ok:  # same weights and inputs: the modes should pick the same tokens (bf16 near-ties may flip one)
        report["tokens_match_first_mode"] = {r["mode"]: r["tokens"] == ok[0]["tokens"] for r in ok}
    if args.device == "cuda":
        report["max_memory_allocated_gib"] = round(torch.cuda.max_memory_allocated() / 2**30, 2)
    report["total_s"] = round(time.perf_counter() - t_start, 1)

    # Human summary.
    log("")
    log(f"HF OpenVLA peer: {report['gpu'] or 'cpu'}, torch {torch.__version__}, transformers "
        f"{transformers.__version__}, timm {timm.__version__}, {args.dtype}{', tiny' if args.tiny else ''}")
    vp = report["vision_projector"]
    if "median_ms" in vp:
        log(f"  towers+projector   median {vp['median_ms']:9.3f} ms   p90 {vp['p90_ms']:9.3f} ms")
    for r in report["modes"]:
        if "error" in r:
            log(f"  {r['mode']:<16} ERROR {r['error'][:300]}")
            continue
        line = (f"  {r['mode']:<16} action median {r['median_ms']:9.3f} ms   p90 {r['p90_ms']:9.3f} ms   "
                f"generate {r['generate_only']['median_ms']:9.3f} ms")
        ph = r.get("phases", {})
        if "prefill" in ph:
            line += (f"   prefill {ph['prefill']['median_ms']:.3f} ms   decode step "
                     f"{ph['decode_step']['median_ms']:.3f} ms")
        elif "error" in ph:
            line += f"   phases ERROR {ph['error'][:200]}"
        if "compile" in r:
            line += f"   [{r['compile'].get('chosen')}]"
        log(line)
    emit(final=True)


if __name__ == "__main__":
    main()
