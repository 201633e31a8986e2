#!/usr/bin/env python3
"""Convert the LLaMA-2 SentencePiece `tokenizer.model` into a Hugging Face fast-tokenizer directory
laid out like the one shipped with `openvla/openvla-7b`.

The conversion is transformers' own slow -> fast converter (`convert_slow_tokenizer`, i.e. the
`LlamaConverter`), followed by `add_special_tokens({"pad_token": "<PAD>"})`, which is what OpenVLA's
training code does and which gives `<PAD>` the id 32000. The directory receives:

    tokenizer.json            (the file the Rust `tokenizers` crate loads)
    tokenizer_config.json     (tokenizer_class "LlamaTokenizer", add_bos_token true, legacy false, ...)
    special_tokens_map.json
    added_tokens.json         ({"<PAD>": 32000})
    tokenizer.model           (a copy of the SentencePiece model, as in the OpenVLA repo)

Needs transformers 4.40.1 (the version OpenVLA pins), sentencepiece and protobuf, e.g.

    $REFENV/bin/python tools/reference/convert_llama_tokenizer.py \
        --model /tmp/llama2-tokenizer.model --out /tmp/llama2-tok

The real LLaMA-2 tokenizer files must not be committed to this repository; write them somewhere
outside it (the integration test `tests/real_tokenizer.rs` reads the directory from
`VLA_LLAMA2_TOKENIZER_DIR`).
"""

import argparse
import json
import os
import sys

PAD_TOKEN = "<PAD>"
PAD_ID = 32000

PROMPT_TEMPLATE = "In: What action should the robot take to {}?\nOut:"
# The ids OpenVLA feeds the model for "put the eggplant in the basket" (BOS ... "Out" ":" then 29871).
EXPECTED_EGGPLANT = [1, 512, 29901, 1724, 3158, 881, 278, 19964, 2125, 304, 1925, 278, 19710,
                     24389, 297, 278, 25972, 29973, 13, 3744, 29901, 29871]


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", required=True, help="path to the LLaMA-2 SentencePiece tokenizer.model")
    p.add_argument("--out", required=True, help="output directory (created if missing)")
    p.add_argument("--legacy", choices=["true", "false"], default="false",
                   help="value of `legacy` for the slow tokenizer and tokenizer_config.json "
                        "(openvla-7b ships false; it does not change tokenizer.json)")
    p.add_argument("--model-max-length", type=int, default=2048)
    p.add_argument("--no-check", action="store_true",
                   help="skip the self-check (reload the directory and tokenize the OpenVLA prompt)")
    return p.parse_args(argv)


def convert(model_path, out_dir, legacy=False, model_max_length=2048):
    import transformers
    from transformers import LlamaTokenizer, LlamaTokenizerFast
    from transformers.convert_slow_tokenizer import convert_slow_tokenizer

    if transformers.__version__ != "4.40.1":
        print(f"warning: transformers {transformers.__version__} (OpenVLA pins 4.40.1)", file=sys.stderr)

    slow = LlamaTokenizer(vocab_file=model_path, legacy=legacy, add_bos_token=True, add_eos_token=False)
    if slow.vocab_size != 32000:
        raise SystemExit(f"{model_path}: expected a 32000-piece LLaMA-2 model, got {slow.vocab_size} pieces")

    backend = convert_slow_tokenizer(slow)  # LlamaConverter: BPE, byte_fallback, Prepend+Replace normalizer
    fast = LlamaTokenizerFast(
        tokenizer_object=backend,
        vocab_file=model_path,  # lets save_pretrained copy tokenizer.model, as in the OpenVLA repo
        legacy=legacy,
        add_bos_token=True,
        add_eos_token=False,
        model_max_length=model_max_length,
        padding_side="right",
        clean_up_tokenization_spaces=False,
    )
    added = fast.add_special_tokens({"pad_token": PAD_TOKEN})
    pad_id = fast.convert_tokens_to_ids(PAD_TOKEN)
    if added != 1 or pad_id != PAD_ID:
        raise SystemExit(f"expected {PAD_TOKEN} to become id {PAD_ID}, got id {pad_id} (added {added})")

    os.makedirs(out_dir, exist_ok=True)
    written = fast.save_pretrained(out_dir)
    return fast, written


def check(out_dir):
    from transformers import AutoTokenizer

    tok = AutoTokenizer.from_pretrained(out_dir)
    ids = tok(PROMPT_TEMPLATE.format("put the eggplant in the basket"), add_special_tokens=True).input_ids
    ids = ids + [29871]
    ok = ids == EXPECTED_EGGPLANT
    print(f"{type(tok).__name__} reloaded from {out_dir}: len={len(tok)}, pad={tok.pad_token!r}/{tok.pad_token_id}")
    print(f"eggplant prompt + 29871: {ids} -> {'OK' if ok else 'MISMATCH, expected ' + str(EXPECTED_EGGPLANT)}")
    libero = PROMPT_TEMPLATE.format(
        "pick up the black bowl between the plate and the ramekin and place it on the plate")
    libero_ids = tok(libero).input_ids + [29871]
    print(f"LIBERO-Spatial prompt + 29871 ({len(libero_ids)} ids): {libero_ids}")
    return ok


def main(argv=None):
    args = parse_args(argv)
    fast, written = convert(args.model, args.out, legacy=args.legacy == "true",
                            model_max_length=args.model_max_length)
    for f in written:
        print("wrote", f)
    with open(os.path.join(args.out, "tokenizer.json"), encoding="utf-8") as fh:
        tj = json.load(fh)
    print("tokenizer.json: model", tj["model"]["type"], "vocab", len(tj["model"]["vocab"]),
          "merges", len(tj["model"]["merges"]), "added", [(t["content"], t["id"]) for t in tj["added_tokens"]])
    if not args.no_check and not check(args.out):
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
