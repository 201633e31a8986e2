"""Writes OpenVLA-7B's config and two uniform width-pruned variants of it into DIR: full.json,
w50.json (16 heads, MLP 5504 in every layer) and w70.json (10 heads, MLP 3302), for the device
scripts' profiles. Usage: python3 kernels/scripts/width_configs.py DIR"""
import json
import sys

out = sys.argv[1]
d = json.load(open("configs/openvla-7b.json"))
json.dump(d, open(f"{out}/full.json", "w"))
for name, heads, f in [("w50", 16, 5504), ("w70", 10, 3302)]:
    e = json.loads(json.dumps(d))
    e["text_config"]["num_hidden_layers"] = 32
    e["dwip"] = {"schema_version": 1, "head_dim": 128, "hidden_size": 4096, "num_hidden_layers": 32,
                 "layers": [{"index": i, "num_attention_heads": heads, "num_key_value_heads": heads,
                             "intermediate_size": f, "protected": False,
                             "source": [{"layer": i, "coef": 1.0}]} for i in range(32)]}
    json.dump(e, open(f"{out}/{name}.json", "w"))
