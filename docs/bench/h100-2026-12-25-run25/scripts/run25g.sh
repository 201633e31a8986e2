#!/bin/bash
# Run 25, call 7: the final build (the wide chain, the q|k|v in it, the release/acquire barrier): the whole GPU suite,
# table3 three times with the tuner's tower choices logged, table4, the plot's report.
T0=$(date +%s); R=$OUT
mkdir -p $R/suite
OUT=$R/suite PHASES=tests LIMIT=170 bash .device-bin/session.sh > $R/suite.log 2>&1
echo "suite rc $? at $(( $(date +%s) - T0 )) s" > $R/s.txt
export LD_LIBRARY_PATH=/usr/local/cuda/lib64:${LD_LIBRARY_PATH:-} VLA_KERNEL_CACHE=/tmp/vla-kernels VLA_REQUIRE_GPU=1
for i in 1 2 3; do
  RUST_LOG=vla_runtime=debug timeout 80 .device-bin/vla-bench table3 --device cuda:0 --json $R/t3-$i.json --markdown $R/t3-$i.md > $R/t3-$i.log 2>&1
  echo "table3 $i rc $? at $(( $(date +%s) - T0 )) s" >> $R/s.txt
done
timeout 90 .device-bin/vla-bench table4 --device cuda:0 --json $R/t4.json --markdown $R/t4.md > $R/t4.log 2>&1
echo "table4 rc $? at $(( $(date +%s) - T0 )) s" >> $R/s.txt
cd $R && cp suite/summary.txt summary-suite.txt
python3 - <<'PY' >> s.txt
import json, glob
for f in sorted(glob.glob('t*.json')):
    d = json.load(open(f))
    print(f, ' '.join('%s %.2f (%.1f) v%.2f' % (r['name'].split('-', 1)[1], r['latency']['median_ms'], 100 * r['fraction_of_floor'], r['phases']['vision_ms']) for r in d['rows']))
PY
for i in 1 2 3; do sed 's/\x1b\[[0-9;]*m//g' t3-$i.log | grep "GEMM tuned" | grep -E "m=(256|261) " | sed 's/.*GEMM tuned //' | sort -u > tuned-$i.txt; done
tar czf files.tar.gz suite t3-*.log t3-2.* t3-1.md t4.log suite.log tuned-*.txt && rm -rf suite t3-*.log t3-2.* t3-1.md t4.log suite.log tuned-*.txt
cat s.txt; grep -v "^|---" summary-suite.txt | cut -c1-160 | grep -E "rc|result" | head -20
