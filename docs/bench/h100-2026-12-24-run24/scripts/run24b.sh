#!/bin/bash
# Run 24, call 2: the staged upload's test, the stamped action's test, the golden policies; then
# table3 four times, alternating VLA_PINNED_UPLOAD=1 (the default) and 0, each with its phases and
# the host's upload / launch / read-back.
export LD_LIBRARY_PATH=/usr/local/cuda/lib64:${LD_LIBRARY_PATH:-} VLA_REQUIRE_GPU=1 VLA_KERNEL_CACHE=/tmp/vla-kernels RUST_BACKTRACE=1
mkdir -p /tmp/vla-kernels && tar xzf .device-bin/kernels.tar.gz -C /tmp/vla-kernels
S=$OUT/summary.txt
(date -u; nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader; cat .device-bin/COMMIT) > $S
timeout 150 .device-bin/cuda_backend --test-threads=1 --nocapture --exact staged_uploads_match_their_data \
  phased_action_matches_cpu_and_tiles_its_span cuda_policy_matches_cpu_dense cuda_policy_matches_cpu_pruned > $OUT/tests.log 2>&1
echo "tests rc $?" >> $S
grep -E "^test |test result" $OUT/tests.log | cut -c1-300 >> $S
i=0
for p in 1 0 1 0; do
  i=$((i + 1))
  VLA_PINNED_UPLOAD=$p timeout 120 .device-bin/vla-bench table3 --device cuda:0 --json $OUT/t3-$i-pin$p.json \
    --markdown $OUT/t3-$i-pin$p.md > $OUT/t3-$i.log 2>&1; echo "table3 $i VLA_PINNED_UPLOAD=$p rc $?" >> $S
  sed -n '/^| row | params (B) | LLM/,/^$/p;/^### Phases/,/^### Floor/p' $OUT/t3-$i-pin$p.md | grep -v "^|---" >> $S
done
cat $S | cut -c1-330
cd $OUT && tar czf files.tar.gz t3-*.log tests.log t3-*.md --remove-files
