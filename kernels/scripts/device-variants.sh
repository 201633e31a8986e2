#!/bin/bash
# One device call that sets engine knobs side by side: for each variant, the 7B decode timing
# (decode part only) and `vla-bench table3`, so each variant's effect on every row is read from one
# machine. The GPU tests run first; a variant that runs the decode chain is left out if the chain's
# test failed. A variant is a comma list of NAME=value (`-` for the defaults); results in
# $OUT/summary.txt (+ t3-<n>.json, n = the variant's place in the list, from 1).
#   VARIANTS="- VLA_CHAIN_RING=8 VLA_CHAIN_RING=8,VLA_CHAIN_QKV=1" LIMIT=400 bash .device-bin/variants.sh
# TIMING=0 leaves the 7B timings out (table3 only); SUITE=0 the GPU test suite and the TMA GEMV's
# test (the chain tests still run). VARIANT_TESTS="test_a test_b" runs those GPU
# tests again under each variant's knobs first (e.g. the golden policies under a path that changes
# bits); their lines go to the summary, the whole log to $OUT/vtests-<n>.log.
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
[ $CHAIN_OK = 1 ] || export VLA_DECODE_CHAIN=0
TT=$(left); TT=$(( TT > 200 ? 120 : TT / 2 ))
[ "${SUITE:-1}" = 1 ] && { timeout $TT $B/cuda_backend --test-threads=1 --skip cluster_gemm_tiles_match_cpu --skip pdl_decode_chain_matches_plain_and_cpu --skip tma_gemv_matches_cpu --skip tma_decode_chain_matches_cpu --skip tma_chain_attention_matches_unfused --skip chain_attention_matches_cpu >> $OUT/tests.log 2>&1; echo "tests rc $?" >> $S; }
# The TMA GEMV apart (its stage waits trap after 4 s, which would poison the tests after it).
[ "${SUITE:-1}" = 1 ] && { timeout 60 $B/cuda_backend --test-threads=1 --nocapture --exact tma_gemv_matches_cpu >> $OUT/tests.log 2>&1; echo "TMA GEMV test rc $?" >> $S; }
# The TMA chain apart too; a variant that turns it on is left out if its test failed.
timeout 60 $B/cuda_backend --test-threads=1 --nocapture --exact tma_decode_chain_matches_cpu >> $OUT/tests.log 2>&1; rc=$?
echo "TMA chain test rc $rc" >> $S; TMA_CHAIN_OK=0; [ $rc = 0 ] && TMA_CHAIN_OK=1
timeout 60 $B/cuda_backend --test-threads=1 --nocapture --exact tma_chain_attention_matches_unfused >> $OUT/tests.log 2>&1; rc=$?
echo "TMA chain attention test rc $rc" >> $S; TMA_ATTN_OK=0; [ $rc = 0 ] && [ $TMA_CHAIN_OK = 1 ] && TMA_ATTN_OK=1
timeout 60 $B/cuda_backend --test-threads=1 --nocapture --exact chain_attention_matches_cpu >> $OUT/tests.log 2>&1; rc=$?
echo "chain attention test rc $rc" >> $S; ATTN_OK=0; [ $rc = 0 ] && [ $CHAIN_OK = 1 ] && ATTN_OK=1
grep -E -A3 "test result|panicked|FAILED" $OUT/tests.log | head -24 >> $S
n=0
for v in ${VARIANTS:--}; do
  n=$((n + 1))
  knobs=(); [ "$v" = - ] || IFS=, read -r -a knobs <<< "$v"
  [ $CHAIN_OK = 0 ] && [[ ",$v," != *",VLA_DECODE_CHAIN=0,"* ]] && { echo "== variant $n: $v left out (the chain's test failed)" >> $S; continue; }
  [ $TMA_CHAIN_OK = 0 ] && [[ ",$v," == *",VLA_CHAIN_TMA=1,"* ]] && { echo "== variant $n: $v left out (the TMA chain's test failed)" >> $S; continue; }
  [ $TMA_ATTN_OK = 0 ] && [[ ",$v," == *",VLA_CHAIN_TMA_ATTN=1,"* ]] && { echo "== variant $n: $v left out (the TMA chain's attention test failed)" >> $S; continue; }
  [ $ATTN_OK = 0 ] && [[ ",$v," == *",VLA_CHAIN_ATTN=1,"* ]] && { echo "== variant $n: $v left out (the chain's attention test failed)" >> $S; continue; }
  [ $(left) -lt 40 ] && break
  echo "== variant $n: $v (left $(left))" >> $S
  if [ -n "${VARIANT_TESTS:-}" ] && [ "$v" != - ]; then
    env "${knobs[@]}" timeout 120 $B/cuda_backend --test-threads=1 --nocapture --exact $VARIANT_TESTS > $OUT/vtests-$n.log 2>&1; echo "variant tests rc $?" >> $S
    grep -E "^test |test result|panicked|rel err|gpu tokens" $OUT/vtests-$n.log | head -40 >> $S
  fi
  if [ "${TIMING:-1}" = 1 ]; then
    env "${knobs[@]}" VLA_TIMING_DECODE_ONLY=1 timeout 90 $B/cuda_backend --ignored --nocapture openvla7b > $W/timing$n.log 2>&1; echo "timing rc $?" >> $S
    grep -E "decode|GEMV|layer parts" $W/timing$n.log >> $S
  fi
  env "${knobs[@]}" timeout 90 $B/vla-bench table3 --device cuda:0 --json $OUT/t3-$n.json --markdown $W/t3-$n.md > $W/t3.log 2>&1; echo "table3 rc $?" >> $S
  sed -n '/^| row | params (B) | LLM/,/^$/p' $W/t3-$n.md >> $S
  sed -n '/^| row | params (B) | width/,/^$/p' $W/t3-$n.md >> $S
done
echo "end (left $(left))" >> $S
tail -c 6000 $S
# A device call brings back at most 8 files: past that, all but the summaries go into one archive.
if [ "$(find "$OUT" -type f | wc -l)" -gt 8 ]; then
  (cd "$OUT" && find . -type f ! -name 'summary*' ! -name files.tar.gz | tar czf files.tar.gz -T - --remove-files)
fi
