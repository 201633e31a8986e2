"""Sums Nsight Compute's per-launch durations (a `--csv --page raw` log with gpu__time_duration.sum)
of one eager action by kernel, for the LLM's prefill (from the prompt's embedding to the first
decode product) and for the decode steps after it; a capture filtered to a few kernels (no gemv
launches) puts everything after the first embedding in the prefill. Usage:
python3 kernels/scripts/ncu_launches.py LOG..."""
import collections
import csv
import sys


def launches(path):
    lines = open(path).read().splitlines()
    start = next(i for i, l in enumerate(lines) if l.startswith('"ID"'))
    rows = list(csv.reader(lines[start:]))
    h = rows[0]
    name, t = h.index("Kernel Name"), h.index("gpu__time_duration.sum")
    unit = rows[1][t]
    scale = {"ns": 1e-3, "us": 1.0, "usecond": 1.0, "nsecond": 1e-3}.get(unit, 1e-3)
    return [(r[name].split("(")[0], float(r[t].replace(",", "")) * scale) for r in rows[2:]]


def table(title, part):
    agg = collections.defaultdict(lambda: [0, 0.0])
    for n, us in part:
        agg[n][0] += 1
        agg[n][1] += us
    print(f"\n{title}: {len(part)} launches, {sum(v[1] for v in agg.values()):.1f} µs busy\n")
    print("| kernel | launches | µs | µs each |\n|---|---|---|---|")
    for n, (k, us) in sorted(agg.items(), key=lambda x: -x[1][1]):
        print(f"| {n} | {k} | {us:.1f} | {us / k:.2f} |")


for path in sys.argv[1:]:
    d = launches(path)
    embeds = [i for i, (n, _) in enumerate(d) if n == "embed"]
    first = embeds[0] if embeds else 0
    dec = next((i for i, (n, _) in enumerate(d) if i > first and n.startswith("gemv")), len(d))
    print(f"## {path}")
    table("before the prompt's embedding (towers, projector)", d[:first])
    table("prefill", d[first:dec])
    table("decode (as far as the capture goes)", d[dec:])
