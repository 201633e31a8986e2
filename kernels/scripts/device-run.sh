#!/bin/bash
# Runs the CUDA checks on the GPU machine from the repository root; everything lands in $OUT.
# Expects .device-bin/{cuda_backend,vla} (stripped release builds with --features cuda; see
# docs/performance.md) and a copy of this script at .device-bin/run.sh (or run it from here).
set -o pipefail
export LD_LIBRARY_PATH=/usr/local/cuda/lib64:${LD_LIBRARY_PATH:-}
export VLA_REQUIRE_GPU=1 VLA_KERNEL_CACHE=/tmp/vla-kernels RUST_BACKTRACE=1
# Kernels compiled on the development machine (build-device-bin.sh), if it could: no NVRTC here.
[ -f .device-bin/kernels.tar.gz ] && mkdir -p /tmp/vla-kernels && tar xzf .device-bin/kernels.tar.gz -C /tmp/vla-kernels
B=.device-bin
date -u | tee $OUT/env.txt
nvidia-smi --query-gpu=name,driver_version,memory.total,clocks.max.sm --format=csv | tee -a $OUT/env.txt
which compute-sanitizer >> $OUT/env.txt 2>&1
echo "== tests" | tee -a $OUT/summary.txt
timeout 150 $B/cuda_backend --test-threads=1 --nocapture 2>&1 | tee $OUT/tests.log | grep -E "^test |test result|panicked|GPU:|gpu tokens|rel err [0-9.e-]+$" | tee -a $OUT/summary.txt
echo "== vla run --device cuda" | tee -a $OUT/summary.txt
(timeout 30 $B/vla demo --cache /tmp/vc >/dev/null 2>&1; timeout 30 $B/vla run --model /tmp/vc/tiny-seed0 --image tests/golden/images/scene_224.png --instruction "open the top drawer of the cabinet" --device cuda --json; echo "rc $?"; timeout 30 $B/vla run --model /tmp/vc/tiny-seed0 --image tests/golden/images/scene_224.png --instruction "open the top drawer of the cabinet" --device cuda:7 ; echo "rc $?") 2>&1 | tail -6 | tee -a $OUT/summary.txt
echo "== timing" | tee -a $OUT/summary.txt
VLA_BENCH_OUT=$OUT/timing.md timeout 150 $B/cuda_backend --ignored --nocapture openvla7b 2>&1 | tee $OUT/timing.log | grep -vE "^$|running|^test " | tail -30 | tee -a $OUT/summary.txt
echo "== memcheck" | tee -a $OUT/summary.txt
timeout ${MEMCHECK_S:-200} compute-sanitizer --tool memcheck --error-exitcode 9 $B/cuda_backend --test-threads=1 --skip openvla7b > $OUT/memcheck.log 2>&1; echo "memcheck rc $?" | tee -a $OUT/summary.txt
grep -E "ERROR SUMMARY|test result|Invalid|========= " $OUT/memcheck.log | head -20 | tee -a $OUT/summary.txt
# A device call brings back at most 8 files: past that, all but the summaries go into one archive.
if [ "$(find "$OUT" -type f | wc -l)" -gt 8 ]; then
  (cd "$OUT" && find . -type f ! -name 'summary*' ! -name files.tar.gz | tar czf files.tar.gz -T - --remove-files)
fi
