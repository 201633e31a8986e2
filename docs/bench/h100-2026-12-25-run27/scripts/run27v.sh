#!/bin/bash
# Run 27, the last call: the bf16-rows test, the attention tests and the golden policies on the
# session's last build, then table3 with the defaults and with VLA_ATTN_KV16=0.
T0=$(date +%s); R=$OUT
export LD_LIBRARY_PATH=/usr/local/cuda/lib64:${LD_LIBRARY_PATH:-} VLA_KERNEL_CACHE=/tmp/vla-kernels VLA_REQUIRE_GPU=1
mkdir -p /tmp/vla-kernels && tar xzf .device-bin/kernels.tar.gz -C /tmp/vla-kernels
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader > $R/s.txt
timeout 120 .device-bin/cuda_backend --test-threads=1 prefill_attention_on_bf16_rows_matches_f32_bits attention_ rope cuda_policy_matches_cpu > $R/tests.log 2>&1
echo "tests rc $? at $(( $(date +%s) - T0 )) s" >> $R/s.txt
grep -E "^test |test result" $R/tests.log >> $R/s.txt
for v in "" "VLA_ATTN_KV16=0"; do
  env $v timeout 60 .device-bin/vla-bench table3 --device cuda:0 --json $R/t3${v:+-kv16off}.json > /dev/null 2>&1
  echo "table3 ${v:-defaults} rc $? at $(( $(date +%s) - T0 )) s" >> $R/s.txt
done
cd $R && python3 - <<'PY' >> s.txt
import json, glob
for f in sorted(glob.glob('t3*.json')):
    d = json.load(open(f))
    print(f, ' '.join('%s %.2f (%.1f) p%.2f' % (r['name'].split('-', 1)[1], r['latency']['median_ms'], 100 * r['fraction_of_floor'], r['phases']['prefill_ms']) for r in d['rows']))
PY
cat s.txt
