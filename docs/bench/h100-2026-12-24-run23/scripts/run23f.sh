#!/bin/bash
# Run 23, call 8: the tuner's 5 samples after 2 warm-ups (new) against 3 after 1 (old), twice each.
export LD_LIBRARY_PATH=/usr/local/cuda/lib64 VLA_KERNEL_CACHE=/tmp/vla-kernels; mkdir -p /tmp/vla-kernels
for d in old new; do tar xzf .device-ab/$d/kernels.tar.gz -C /tmp/vla-kernels; done
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader
i=0
for b in new old new old; do
  i=$((i + 1))
  RUST_LOG=vla_runtime=debug timeout 50 .device-ab/$b/vla-bench table3 --device cuda:0 --json $OUT/t3-$i-$b.json > $OUT/log.txt 2>&1; echo "$i $b rc $?"
  grep "GEMM tuned" $OUT/log.txt | sed 's/\x1b\[[0-9;]*m//g; s/.*GEMM tuned//; s/us=[0-9.]*//' | sort > $OUT/tuned-$i-$b.txt
done
rm -f $OUT/log.txt
echo "new runs differ in $(diff $OUT/tuned-1-new.txt $OUT/tuned-3-new.txt | grep -c '^<') choices; old runs in $(diff $OUT/tuned-2-old.txt $OUT/tuned-4-old.txt | grep -c '^<')"
cd $OUT && for f in t3-*.json; do python3 -c "
import json; d=json.load(open('$f'))
print('$f', '; '.join('%s %.2f (%.1f) tw %.2f/%.2f pf %.2f' % (r['label'].replace(' width','w').replace(' depth','d'), r['latency']['median_ms'] if isinstance(r['latency'],dict) else r['latency'], 100*r['fraction_of_floor'], r['phases']['towers_ms'][0], r['phases']['towers_ms'][1], r['phases']['prefill_ms']) for r in d['rows']))"; done
