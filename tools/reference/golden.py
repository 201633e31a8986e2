#!/usr/bin/env python3
"""Golden outputs from OpenVLA's own Hugging Face code, for the runtime's parity tests.

Runs the reference implementation (the `prismatic/extern/hf` modules of an OpenVLA checkout, imported
from the path given on the command line, never copied) on model directories written by
`vla-tools make-tiny`, and writes, per case: the prompt ids, pixel statistics, the 7 generated tokens,
the actions, the final-norm hidden state at the 7 deciding positions and the top-2 logit margins, once
with the model in float32 and once in bfloat16.

Two things are adapted so that the reference code can run a *tiny* model:
  * `timm.create_model` is replaced, while the model is built, by a function that builds a timm
    `VisionTransformer` with the dims of the config's `vision_towers` block (same class, same forward
    code; OpenVLA's own code then patches LayerScale and `get_intermediate_layers` as usual);
  * for a pruned checkpoint (config `dwip` block), each decoder layer's projections are replaced by
    `nn.Linear`s of the pruned shapes and the attention module's head counts are set to match (the
    approach LLM-Pruner uses, since HF's LlamaConfig cannot express per-layer widths).
Weights are then loaded with `load_state_dict(strict=True)`, so every tensor name and shape of the
checkpoint is checked against the reference module tree.

Stack (pin exactly): torch 2.2.2, transformers 4.40.1, timm 0.9.16, tokenizers 0.19.1, numpy 1.26.4,
pillow 10.4.0, sentencepiece, protobuf.

Usage:
  vla-tools make-tiny --out /tmp/tiny --seed 0
  vla-tools make-tiny --out /tmp/tiny-pruned --seed 0 --variant pruned
  python tools/reference/golden.py --openvla-repo PATH/TO/openvla \
      --model /tmp/tiny --model /tmp/tiny-pruned --out tests/golden
"""

import argparse
import hashlib
import importlib.util
import json
import os
import sys
from pathlib import Path

import numpy as np
import PIL
import timm
import tokenizers
import torch
import torch.nn as nn
import transformers
from PIL import Image

INSTRUCTIONS = [
    "put the eggplant in the basket",
    "Pick up the black bowl between the plate and the ramekin and place it on the plate",
    "open the top drawer of the cabinet",
]


def import_openvla_hf(repo: Path):
    """Imports <repo>/prismatic/extern/hf as a standalone package (its __init__ is light)."""
    pkg_dir = repo / "prismatic" / "extern" / "hf"
    if not (pkg_dir / "modeling_prismatic.py").exists():
        sys.exit(f"{pkg_dir}: no modeling_prismatic.py; pass the root of an OpenVLA checkout")
    spec = importlib.util.spec_from_file_location(
        "openvla_hf", pkg_dir / "__init__.py", submodule_search_locations=[str(pkg_dir)]
    )
    pkg = importlib.util.module_from_spec(spec)
    sys.modules["openvla_hf"] = pkg
    spec.loader.exec_module(pkg)
    import openvla_hf.configuration_prismatic as conf  # noqa: E402
    import openvla_hf.modeling_prismatic as modeling  # noqa: E402
    import openvla_hf.processing_prismatic as processing  # noqa: E402

    return conf, modeling, processing


def tiny_tower_factory(towers):
    """A stand-in for timm.create_model that builds the configured tiny towers, in call order."""
    from timm.models.vision_transformer import VisionTransformer

    calls = iter(towers)

    def create_model(model_id, pretrained=False, num_classes=0, img_size=224, act_layer=None, **kw):
        t = next(calls)
        assert not pretrained and num_classes == 0
        return VisionTransformer(
            img_size=img_size,
            patch_size=t["patch_size"],
            embed_dim=t["embed_dim"],
            depth=t["depth"],
            num_heads=t["num_heads"],
            mlp_ratio=(t["mlp_hidden_dim"] + 0.5) / t["embed_dim"],
            qkv_bias=True,
            class_token=t["class_token"],
            reg_tokens=t["num_registers"],
            no_embed_class=True,
            init_values=1e-5 if t["layerscale"] else None,
            global_pool="map" if t.get("attn_pool") else ("token" if t["class_token"] else "avg"),
            num_classes=0,
            act_layer=act_layer,
        )

    return create_model


def prune_decoder(lm, dwip, hidden):
    """Gives each decoder layer the widths of the dwip block."""
    hd = dwip["head_dim"]
    for layer, w in zip(lm.model.layers, dwip["layers"]):
        h, kv, f = w["num_attention_heads"], w["num_key_value_heads"], w["intermediate_size"]
        a = layer.self_attn
        a.num_heads, a.num_key_value_heads = h, kv
        a.num_key_value_groups = h // kv
        a.hidden_size = h * hd
        a.q_proj = nn.Linear(hidden, h * hd, bias=False)
        a.k_proj = nn.Linear(hidden, kv * hd, bias=False)
        a.v_proj = nn.Linear(hidden, kv * hd, bias=False)
        a.o_proj = nn.Linear(h * hd, hidden, bias=False)
        m = layer.mlp
        m.intermediate_size = f
        m.gate_proj = nn.Linear(hidden, f, bias=False)
        m.up_proj = nn.Linear(hidden, f, bias=False)
        m.down_proj = nn.Linear(f, hidden, bias=False)


def build_model(conf, modeling, model_dir: Path, dtype):
    from safetensors.torch import load_file

    raw = json.loads((model_dir / "config.json").read_text())
    config = conf.OpenVLAConfig(**raw)
    config._attn_implementation = "sdpa"  # FA2 needs a GPU; eager trips over the mask (OpenVLA #58)
    real_create = timm.create_model
    if "vision_towers" in raw:
        timm.create_model = tiny_tower_factory(raw["vision_towers"])
    torch.set_default_dtype(dtype)  # as from_pretrained(torch_dtype=...) does; RoPE inv_freq stays f32
    try:
        model = modeling.OpenVLAForActionPrediction(config)
    finally:
        torch.set_default_dtype(torch.float32)
        timm.create_model = real_create
    if "dwip" in raw:
        prune_decoder(model.language_model, raw["dwip"], raw["text_config"]["hidden_size"])
        model.to(dtype)
    state = load_file(str(model_dir / "model.safetensors"))
    model.load_state_dict({k: v.to(dtype) for k, v in state.items()}, strict=True)
    return model.eval(), raw


def scene(width, height, seed):
    """A smooth synthetic camera frame (deterministic), so PNG files stay small."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:height, 0:width].astype(np.float64)
    u, v = x / width, y / height
    img = np.zeros((height, width, 3))
    for c in range(3):
        a, b, p = rng.uniform(2, 9, 3)
        img[..., c] = 128 + 70 * np.sin(a * u * 3.1 + p) * np.cos(b * v * 2.3 + c) + 40 * (v - 0.5)
    for _ in range(5):
        cx, cy, r = rng.uniform(0.1, 0.9), rng.uniform(0.2, 0.9), rng.uniform(0.04, 0.15)
        mask = ((u - cx) * width / height) ** 2 + (v - cy) ** 2 < r * r
        img[mask] = rng.uniform(0, 255, 3)
    return Image.fromarray(np.clip(img, 0, 255).round().astype(np.uint8), "RGB")


def make_images(out: Path):
    out.mkdir(parents=True, exist_ok=True)
    specs = [("scene_640x480.png", 640, 480, 1), ("scene_224.png", 224, 224, 2), ("scene_256.png", 256, 256, 3)]
    names = []
    for name, w, h, seed in specs:
        scene(w, h, seed).save(out / name)
        names.append(name)
    return names


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def f8(xs):
    return [float("%.8g" % x) for x in xs]


@torch.inference_mode()
def run_case(model, processor, image, instruction, unnorm_key, dtype):
    prompt = f"In: What action should the robot take to {instruction.lower()}?\nOut:"
    inputs = processor(prompt, image)
    pixel_values = inputs["pixel_values"]
    inputs = {"input_ids": inputs["input_ids"], "attention_mask": inputs["attention_mask"],
              "pixel_values": pixel_values.to(dtype)}
    hidden, margins, generated = [], [], []
    h1 = model.language_model.model.norm.register_forward_hook(lambda m, i, o: hidden.append(o[0, -1].float()))

    def on_logits(m, i, o):
        top = torch.topk(o[0, -1].float(), 2).values
        margins.append(float(top[0] - top[1]))

    h2 = model.language_model.lm_head.register_forward_hook(on_logits)
    real_generate = model.generate

    def generate(*a, **k):
        out = real_generate(*a, **k)
        generated.append(out)
        return out

    model.generate = generate
    try:
        actions = model.predict_action(**inputs, unnorm_key=unnorm_key, do_sample=False)
    finally:
        h1.remove(), h2.remove()
        model.generate = real_generate
    n = len(actions)
    ids = generated[0][0]
    prompt_ids = inputs["input_ids"][0].tolist()
    if prompt_ids[-1] != 29871:
        prompt_ids.append(29871)
    assert len(hidden) == n and len(margins) == n, (len(hidden), len(margins))
    return prompt_ids, pixel_values, {
        "tokens": ids[-n:].tolist(),
        "actions": [float(a) for a in actions],
        "hidden": f8(torch.stack(hidden).flatten().tolist()),
        "logit_margins": f8(margins),
    }


def pixel_stats(pv):
    x = pv[0].double().reshape(pv.shape[1], -1)
    return {"mean": x.mean(1).tolist(), "std": x.std(1, unbiased=False).tolist(),
            "min": x.min(1).values.tolist(), "max": x.max(1).values.tolist()}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--openvla-repo", required=True, type=Path, help="root of an OpenVLA checkout")
    ap.add_argument("--model", required=True, action="append", type=Path, help="model directory (repeatable)")
    ap.add_argument("--out", required=True, type=Path, help="folder for <model name>.json and images/")
    args = ap.parse_args()
    torch.manual_seed(0)
    torch.set_num_threads(max(1, os.cpu_count() or 1))
    conf, modeling, processing = import_openvla_hf(args.openvla_repo)
    images = make_images(args.out / "images")
    versions = {"torch": torch.__version__, "transformers": transformers.__version__, "timm": timm.__version__,
                "tokenizers": tokenizers.__version__, "numpy": np.__version__, "pillow": PIL.__version__}
    for model_dir in args.model:
        tok = transformers.AutoTokenizer.from_pretrained(str(model_dir))
        improc = processing.PrismaticImageProcessor.from_pretrained(str(model_dir))
        processor = processing.PrismaticProcessor(image_processor=improc, tokenizer=tok)
        models = {name: build_model(conf, modeling, model_dir, dt) for name, dt in
                  (("f32", torch.float32), ("bf16", torch.bfloat16))}
        raw = models["f32"][1]
        unnorm_key = next(iter(raw["norm_stats"]))
        cases = []
        for i, (img_name, instruction) in enumerate(zip(images, INSTRUCTIONS)):
            image = Image.open(args.out / "images" / img_name).convert("RGB")
            case = {"image": f"images/{img_name}", "instruction": instruction, "unnorm_key": unnorm_key}
            for name, (model, _) in models.items():
                ids, pv, res = run_case(model, processor, image, instruction, unnorm_key,
                                        torch.float32 if name == "f32" else torch.bfloat16)
                case["prompt_ids"], case["pixel_stats"] = ids, pixel_stats(pv)
                case[name] = res
            cases.append(case)
            print(f"{model_dir.name} case {i}: f32 {case['f32']['tokens']} bf16 {case['bf16']['tokens']}", flush=True)
        golden = {
            "model": model_dir.name,
            "weights_sha256": sha256(model_dir / "model.safetensors"),
            "config_dwip": "dwip" in raw,
            "reference": "OpenVLA prismatic/extern/hf (OpenVLAForActionPrediction.predict_action), SDPA attention, CPU",
            "versions": versions,
            "cases": cases,
        }
        out = args.out / f"{model_dir.name}.json"
        out.write_text(json.dumps(golden, indent=1) + "\n")
        print(f"wrote {out}")


if __name__ == "__main__":
    main()
