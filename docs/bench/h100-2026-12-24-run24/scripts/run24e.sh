#!/bin/bash
# Run 24, call 5: as call 4 (run24d.sh), with the branch products on the swapped tiles only (VLA_BRANCH_SHARE, default on)
# against each as if alone (=0): table3 eight times, alternating, the tuner's choices logged; the
# golden policies and the stamped action's test first.
export LD_LIBRARY_PATH=/usr/local/cuda/lib64:${LD_LIBRARY_PATH:-} VLA_REQUIRE_GPU=1 VLA_KERNEL_CACHE=/tmp/vla-kernels RUST_BACKTRACE=1
mkdir -p /tmp/vla-kernels && tar xzf .device-bin/kernels.tar.gz -C /tmp/vla-kernels
S=$OUT/summary.txt
(date -u; nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader; cat .device-bin/COMMIT) > $S
timeout 150 .device-bin/cuda_backend --test-threads=1 --nocapture --exact phased_action_matches_cpu_and_tiles_its_span \
  cuda_policy_matches_cpu_dense cuda_policy_matches_cpu_pruned tower_mlp_handoff_matches_two_steps_and_cpu \
  grouped_qkv_gemm_matches_cpu > $OUT/tests.log 2>&1; echo "tests rc $?" >> $S
grep -E "^test |test result" $OUT/tests.log | cut -c1-200 >> $S
i=0
for v in 1 0 1 0 1 0 1 0; do
  i=$((i + 1))
  VLA_BRANCH_SHARE=$v RUST_LOG=vla_runtime=debug timeout 80 .device-bin/vla-bench table3 --device cuda:0 \
    --json $OUT/t3-$i-share$v.json > $OUT/t3-$i.log 2>&1; echo "table3 $i VLA_BRANCH_SHARE=$v rc $?" >> $S
  grep "GEMM tuned" $OUT/t3-$i.log | grep -E "m=(256|261) " | sed 's/.*GEMM tuned//' | sort -u > $OUT/tuned-$i-share$v.txt
done
cd $OUT && python3 - <<'PY' >> summary.txt
import json, glob
for f in sorted(glob.glob('t3-*.json'), key=lambda x: int(x.split('-')[1])):
    d = json.load(open(f))
    print(f, ' '.join('%s %.2f (%.1f) v%.2f' % (r['name'][7:], r['latency']['median_ms'], 100 * r['fraction_of_floor'], r['phases']['vision_ms']) for r in d['rows']))
PY
cat summary.txt | cut -c1-400
tar czf files.tar.gz t3-*.log tests.log tuned-*.txt t3-[2-8]-*.json --remove-files
