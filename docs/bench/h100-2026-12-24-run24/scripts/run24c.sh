#!/bin/bash
# Run 24, call 3: the whole GPU suite at the phased action's build, table4, then table3 under the
# defaults and under the decode chain's fused forms, the decode phases measured inside the action.
T0=$(date +%s); R=$OUT
mkdir -p $R/suite
OUT=$R/suite PHASES=tests LIMIT=170 bash .device-bin/session.sh > $R/suite.log 2>&1
echo "suite rc $? at $(( $(date +%s) - T0 )) s" > $R/s.txt
export LD_LIBRARY_PATH=/usr/local/cuda/lib64:${LD_LIBRARY_PATH:-} VLA_KERNEL_CACHE=/tmp/vla-kernels VLA_REQUIRE_GPU=1
timeout 90 .device-bin/vla-bench table4 --device cuda:0 --json $R/t4.json --markdown $R/t4.md > $R/t4.log 2>&1
echo "table4 rc $? at $(( $(date +%s) - T0 )) s" >> $R/s.txt
i=0
for v in X=1 VLA_CHAIN_QKV=1 VLA_CHAIN_ATTN=1 VLA_CHAIN_ATTN=1,VLA_CHAIN_QKV=1 X=1; do
  i=$((i + 1)); [ $(( $(date +%s) - T0 )) -gt 500 ] && { echo "table3 $v skipped" >> $R/s.txt; continue; }
  env ${v//,/ } timeout 80 .device-bin/vla-bench table3 --device cuda:0 --json $R/t3-$i.json --markdown $R/t3-$i.md > $R/t3-$i.log 2>&1
  echo "table3 $i $v rc $? at $(( $(date +%s) - T0 )) s" >> $R/s.txt
done
cd $R && cp suite/summary.txt summary-suite.txt
python3 - <<'PY' >> s.txt
import json, glob
for f in sorted(glob.glob('t3-*.json')):
    d = json.load(open(f))
    for r in d['rows']:
        p, fl = r['phases'], r['floor']
        print(f, r['name'][7:], 'ms %.2f (%.1f %%) vision %.2f prefill %.2f decode %.3f (floor %.3f) outside %.2f' % (
            r['latency']['median_ms'], 100 * r['fraction_of_floor'], p['vision_ms'], p['prefill_ms'],
            sum(p['decode_ms']) / len(p['decode_ms']), fl['decode_ms'] / fl['decode_steps'], p['outside_ms']))
PY
tar czf files.tar.gz suite t3-*.md t3-*.log t3-[2-9].json t4.log suite.log && rm -rf suite t3-*.md t3-*.log t3-[2-9].json t4.log suite.log
cat s.txt; grep -v "^|---" summary-suite.txt | cut -c1-200 | head -40; grep "^| " t4.md | head -10
