#!/bin/bash
# Run 24, call 1: table3 twice with its phases from clock stamps inside the recorded action (the
# tuner's choices logged), the stamped action's test and the golden policies, the layer timings.
export LD_LIBRARY_PATH=/usr/local/cuda/lib64:${LD_LIBRARY_PATH:-} VLA_REQUIRE_GPU=1 VLA_KERNEL_CACHE=/tmp/vla-kernels RUST_BACKTRACE=1
mkdir -p /tmp/vla-kernels && tar xzf .device-bin/kernels.tar.gz -C /tmp/vla-kernels
S=$OUT/summary.txt
(date -u; nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader; cat .device-bin/COMMIT) > $S
timeout 150 .device-bin/cuda_backend --test-threads=1 --nocapture --exact phased_action_matches_cpu_and_tiles_its_span \
  cuda_policy_matches_cpu_dense cuda_policy_matches_cpu_pruned > $OUT/tests.log 2>&1; echo "tests rc $?" >> $S
grep -E "^test |test result|phased call|gpu tokens" $OUT/tests.log | cut -c1-700 >> $S
for i in 1 2; do
  RUST_LOG=vla_runtime=debug timeout 120 .device-bin/vla-bench table3 --device cuda:0 --json $OUT/t3-$i.json \
    --markdown $OUT/t3-$i.md > $OUT/t3-$i.log 2>&1; echo "table3 $i rc $?" >> $S
  sed -n '/^| row | params (B) | LLM/,/^$/p;/^### Phases/,/^### Floor/p' $OUT/t3-$i.md >> $S
done
VLA_TIMING_DECODE_ONLY=1 timeout 80 .device-bin/cuda_backend --ignored --nocapture openvla7b > $OUT/tm.log 2>&1; echo "timing rc $?" >> $S
grep -E "decode step \(CUDA graph replay\):|graph .* µs/layer|layer parts" $OUT/tm.log | cut -c1-300 >> $S
cat $S | cut -c1-400
cd $OUT && grep -h "GEMM tuned" t3-*.log > tuned.txt; tar czf files.tar.gz t3-*.log tm.log tests.log --remove-files
