#!/bin/bash
# Run 27, the tables alone on an H100 (the suite passed at the same commit on an H200, call 8):
# table3 three times, table4, the decode timings.
T0=$(date +%s); R=$OUT
export LD_LIBRARY_PATH=/usr/local/cuda/lib64:${LD_LIBRARY_PATH:-} VLA_KERNEL_CACHE=/tmp/vla-kernels VLA_REQUIRE_GPU=1
mkdir -p /tmp/vla-kernels && tar xzf .device-bin/kernels.tar.gz -C /tmp/vla-kernels
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader > $R/s.txt
for i in 1 2 3; do
  timeout 80 .device-bin/vla-bench table3 --device cuda:0 --json $R/t3-$i.json --markdown $R/t3-$i.md > $R/t3-$i.log 2>&1
  echo "table3 $i rc $? at $(( $(date +%s) - T0 )) s" >> $R/s.txt
done
timeout 90 .device-bin/vla-bench table4 --device cuda:0 --json $R/t4.json --markdown $R/t4.md > $R/t4.log 2>&1
echo "table4 rc $? at $(( $(date +%s) - T0 )) s" >> $R/s.txt
VLA_TIMING_DECODE_ONLY=1 timeout 90 .device-bin/cuda_backend --ignored --nocapture openvla7b > $R/timing.log 2>&1
echo "timing rc $? at $(( $(date +%s) - T0 )) s" >> $R/s.txt
cd $R && python3 - <<'PY' >> s.txt
import json, glob
for f in sorted(glob.glob('t*.json')):
    d = json.load(open(f))
    print(f, ' '.join('%s %.2f (%.1f) p%.2f' % (r['name'].split('-', 1)[1], r['latency']['median_ms'], 100 * r['fraction_of_floor'], r['phases']['prefill_ms']) for r in d['rows']))
PY
grep -E "decode step \(CUDA graph replay\):|layer, width|layer parts" timing.log | cut -c1-300 > timing-lines.txt
tar czf files.tar.gz t3-*.log t4.log timing.log t3-2.* && rm -f t3-*.log t4.log timing.log t3-2.*
cat s.txt timing-lines.txt; grep -A5 "^| row | params (B) | width" t3-1.md
