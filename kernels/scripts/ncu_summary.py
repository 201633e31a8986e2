#!/usr/bin/env python3
"""Summarizes Nsight Compute raw CSV logs (device-profile.sh) as markdown: per kernel and grid, the
launches, mean duration, DRAM bytes and bandwidth; and the totals per decode layer (one decode
attention launch per layer and step)."""
import csv
import os
import sys

# Units to µs and MB (ncu writes either spelling, depending on the version).
SCALE = {"ns": 1e-3, "us": 1.0, "ms": 1e3, "s": 1e6, "nsecond": 1e-3, "usecond": 1.0, "msecond": 1e3,
         "second": 1e6, "byte": 1e-6, "KB": 1e-3, "MB": 1.0, "GB": 1e3, "Kbyte": 1e-3, "Mbyte": 1.0,
         "Gbyte": 1e3}


def rows(path):
    with open(path, errors="replace") as f:
        lines = [l for l in f if not l.startswith("==")]
    start = next((i for i, l in enumerate(lines) if l.startswith('"ID"')), None)
    if start is None:
        return []
    r = list(csv.reader(lines[start:]))
    head, units, body = r[0], r[1], r[2:]
    out = []
    for b in body:
        if len(b) != len(head):
            continue
        d = dict(zip(head, b))
        for k, u in zip(head, units):
            if u in SCALE:
                try:
                    d[k] = float(d[k].replace(",", "")) * SCALE[u]
                except ValueError:
                    d[k] = 0.0
        out.append(d)
    return out


def summary(path):
    rs = rows(path)
    name = os.path.basename(path)
    print(f"## {name}\n")
    if not rs:
        print("no kernels recorded\n")
        return
    t = "gpu__time_duration.sum"
    rd, wr = "dram__bytes_read.sum", "dram__bytes_write.sum"
    groups = {}
    for d in rs:
        key = (d["Kernel Name"].split("(")[0], d.get("launch__grid_size", ""))
        g = groups.setdefault(key, [])
        g.append(d)
    layers = sum(len(v) for (k, _), v in groups.items() if k.startswith("attn_decode"))
    print("| kernel | grid | launches | µs (mean) | MB read + written | GB/s | regs | active warps % |")
    print("|---|---|---|---|---|---|---|---|")
    tot_us = tot_mb = 0.0
    for (k, grid), v in groups.items():
        us = sum(d[t] for d in v) / len(v)
        mb = sum(d[rd] + d[wr] for d in v) / len(v)
        tot_us += us * len(v)
        tot_mb += mb * len(v)
        print(f"| {k} | {grid} | {len(v)} | {us:.2f} | {mb:.2f} | {mb / us * 1e3 if us else 0:.0f} | "
              f"{v[0].get('launch__registers_per_thread', '')} | "
              f"{sum(float(d.get('sm__warps_active.avg.pct_of_peak_sustained_active', 0) or 0) for d in v) / len(v):.0f} |")
    print(f"\n{len(rs)} launches, {tot_us / 1e3:.3f} ms, {tot_mb / 1e3:.2f} GB read + written "
          f"({tot_mb / tot_us * 1e3 if tot_us else 0:.0f} GB/s)", end="")
    if layers:
        print(f"; {layers} decode attention launches: {tot_us / layers:.1f} µs and {tot_mb / layers:.1f} MB "
              "per layer (the lm_head, argmax and embedding shared out)")
    print("\n")


for p in sys.argv[1:]:
    summary(p)
