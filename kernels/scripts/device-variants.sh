#!/bin/bash
# One device call that sets decode launch variants side by side (VLA_DECODE_CHAIN × VLA_GEMV_U8,
# PDL on): for each, the 7B decode timing (decode part only) and `vla-bench table3`, so each
# variant's effect on every row is read from one machine. The GPU tests run first; a variant whose
# path failed its test is left out. Results in $OUT/summary.txt (+ t3-<chain><u8>.json).
#   VARIANTS="1:0 0:0 0:1" LIMIT=400 bash .device-bin/variants.sh
T0=$(date +%s); left() { echo $(( ${LIMIT:-400} - ($(date +%s) - T0) )); }
export LD_LIBRARY_PATH=/usr/local/cuda/lib64:${LD_LIBRARY_PATH:-}
export VLA_REQUIRE_GPU=1 VLA_KERNEL_CACHE=/tmp/vla-kernels RUST_BACKTRACE=1
# Kernels compiled on the development machine (build-device-bin.sh), if it could: no NVRTC here.
[ -f .device-bin/kernels.tar.gz ] && mkdir -p /tmp/vla-kernels && tar xzf .device-bin/kernels.tar.gz -C /tmp/vla-kernels
W=$(mktemp -d); B=.device-bin; S=$OUT/summary.txt
(date -u; nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader) > $S
# A cheap test first fills the kernel cache: a cold machine spends more than 40 s in NVRTC (run 13),
# which must not count against the chain test's bound.
timeout 240 $B/cuda_backend --test-threads=1 --nocapture --exact norms_match_cpu > $OUT/tests.log 2>&1
timeout 60 $B/cuda_backend --test-threads=1 --nocapture --exact pdl_decode_chain_matches_plain_and_cpu >> $OUT/tests.log 2>&1; rc=$?
echo "decode chain test rc $rc" >> $S; CHAIN_OK=0; [ $rc = 0 ] && CHAIN_OK=1
TT=$(left); TT=$(( TT > 200 ? 120 : TT / 2 ))
timeout $TT $B/cuda_backend --test-threads=1 --skip cluster_gemm_tiles_match_cpu --skip pdl_decode_chain_matches_plain_and_cpu >> $OUT/tests.log 2>&1; echo "tests rc $?" >> $S
grep -E "test result|panicked|FAILED" $OUT/tests.log | head -10 >> $S
for v in ${VARIANTS:-1:0 0:0 0:1}; do
  c=${v%%:*}; u=${v##*:}
  [ "$c" = 1 ] && [ $CHAIN_OK = 0 ] && continue
  [ $(left) -lt 40 ] && break
  echo "== VLA_DECODE_CHAIN=$c VLA_GEMV_U8=$u (left $(left))" >> $S
  VLA_TIMING_DECODE_ONLY=1 VLA_DECODE_CHAIN=$c VLA_GEMV_U8=$u timeout 90 $B/cuda_backend --ignored --nocapture openvla7b > $W/timing$c$u.log 2>&1; echo "timing rc $?" >> $S
  grep -E "decode|GEMV|layer parts" $W/timing$c$u.log >> $S
  VLA_DECODE_CHAIN=$c VLA_GEMV_U8=$u timeout 90 $B/vla-bench table3 --device cuda:0 --json $OUT/t3-$c$u.json --markdown $W/t3-$c$u.md > $W/t3.log 2>&1; echo "table3 rc $?" >> $S
  sed -n '/^| row | params (B) | LLM/,/^$/p' $W/t3-$c$u.md >> $S
  sed -n '/^| row | params (B) | width/,/^$/p' $W/t3-$c$u.md >> $S
done
echo "end (left $(left))" >> $S
tail -c 6000 $S
