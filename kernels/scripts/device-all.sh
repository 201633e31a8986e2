#!/bin/bash
# One device call: GPU tests, 7B op timings, vla-bench table3 and table4, the HF peer (sdpa). Results
# in $OUT (at most 8 files come back: the table4 plot is rendered later from t4.json, `vla-bench render`).
# A call runs at most 10 minutes: `all.sh tests` (GPU tests, one action) and `all.sh bench` (table3,
# table4, the HF peer, per-op timings) fit one call each; no argument runs both. device-session.sh
# does a whole session's checks in one call, the launch variants included.
PHASE=${1:-all}
export LD_LIBRARY_PATH=/usr/local/cuda/lib64:${LD_LIBRARY_PATH:-}
export VLA_REQUIRE_GPU=1 VLA_KERNEL_CACHE=/tmp/vla-kernels RUST_BACKTRACE=1
# Kernels compiled on the development machine (build-device-bin.sh), if it could: no NVRTC here.
[ -f .device-bin/kernels.tar.gz ] && mkdir -p /tmp/vla-kernels && tar xzf .device-bin/kernels.tar.gz -C /tmp/vla-kernels
B=.device-bin; S=$OUT/summary.txt
(date -u; nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader) | tee $S
if [ "$PHASE" != bench ]; then
echo "== tests" >> $S
timeout ${T_TESTS:-300} $B/cuda_backend --test-threads=1 --nocapture > $OUT/tests.log 2>&1; echo "tests rc $?" >> $S
grep -E "^test |test result|panicked|gpu tokens" $OUT/tests.log | head -60 >> $S
echo "== vla run" >> $S
(timeout 30 $B/vla demo --cache /tmp/vc >/dev/null 2>&1; timeout 30 $B/vla run --model /tmp/vc/tiny-seed0 --image tests/golden/images/scene_224.png --instruction "open the top drawer of the cabinet" --device cuda --json; echo "rc $?") 2>&1 | tail -3 >> $S
fi
if [ "$PHASE" != tests ]; then
echo "== table3" >> $S
timeout ${T_T3:-150} $B/vla-bench table3 --device cuda:0 --json $OUT/t3.json --markdown $OUT/t3.md --plot $OUT/t3.png > /tmp/t3.log 2>&1; echo "table3 rc $?" >> $S
tail -5 /tmp/t3.log >> $S
echo "== table4" >> $S
timeout ${T_T4:-120} $B/vla-bench table4 --device cuda:0 --json $OUT/t4.json --markdown $OUT/t4.md > /tmp/t4.log 2>&1; echo "table4 rc $?" >> $S
tail -3 /tmp/t4.log >> $S
echo "== hf peer" >> $S
timeout ${T_HF:-120} python3 benches/peers/hf_openvla.py --modes sdpa --budget-s 90 --json $OUT/hf.json > /tmp/peer.log 2>&1; echo "peer rc $?" >> $S
tail -12 /tmp/peer.log >> $S
echo "== timing" >> $S
VLA_BENCH_OUT=$OUT/timing.md timeout ${T_TIMING:-100} $B/cuda_backend --ignored --nocapture openvla7b > /tmp/timing.log 2>&1; echo "timing rc $?" >> $S
grep -vE "^$|running|^test " /tmp/timing.log | tail -60 >> $S
fi
cat $S | tail -70
# A device call brings back at most 8 files: past that, all but the summaries go into one archive.
if [ "$(find "$OUT" -type f | wc -l)" -gt 8 ]; then
  (cd "$OUT" && find . -type f ! -name 'summary*' ! -name files.tar.gz | tar czf files.tar.gz -T - --remove-files)
fi
