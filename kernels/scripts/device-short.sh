#!/bin/bash
# A short call for little device time (LIMIT seconds, default 330): the GPU tests (a new path that
# fails its test stays off for the rest), `vla-bench table3`, then the 7B timing up to its decode-only
# stop with what is left. Results in $OUT. Expects .device-bin/ from build-device-bin.sh.
T0=$(date +%s); left() { echo $(( ${LIMIT:-330} - ($(date +%s) - T0) )); }
B=.device-bin; S=$OUT/summary.txt
export LD_LIBRARY_PATH=/usr/local/cuda/lib64 VLA_REQUIRE_GPU=1 VLA_KERNEL_CACHE=/tmp/vla-kernels RUST_BACKTRACE=1
# Kernels compiled on the development machine (build-device-bin.sh), if it could: no NVRTC here.
[ -f .device-bin/kernels.tar.gz ] && mkdir -p /tmp/vla-kernels && tar xzf .device-bin/kernels.tar.gz -C /tmp/vla-kernels
(date -u; nvidia-smi --query-gpu=name,driver_version --format=csv,noheader) > $S
# A cheap test first fills the kernel cache: a cold machine spends more than 40 s in NVRTC (run 13),
# which must not count against the chain test's bound.
timeout 240 $B/cuda_backend --test-threads=1 --nocapture --exact norms_match_cpu > $OUT/tests.log 2>&1
timeout 40 $B/cuda_backend --test-threads=1 --nocapture --exact pdl_decode_chain_matches_plain_and_cpu >> $OUT/tests.log 2>&1; rc=$?
echo "decode chain test rc $rc" >> $S; [ $rc = 0 ] || export VLA_DECODE_CHAIN=0
timeout ${TT:-150} $B/cuda_backend --test-threads=1 --nocapture --skip cluster_gemm_tiles_match_cpu --skip pdl_decode_chain_matches_plain_and_cpu --skip tma_gemv_matches_cpu --skip tma_decode_chain_matches_cpu --skip tma_chain_attention_matches_unfused --skip chain_attention_matches_cpu --skip openvla7b >> $OUT/tests.log 2>&1; echo "tests rc $?" >> $S
# The TMA GEMV apart (its stage waits trap after 4 s, which would poison the tests after it).
timeout 60 $B/cuda_backend --test-threads=1 --nocapture --exact tma_gemv_matches_cpu >> $OUT/tests.log 2>&1; echo "TMA GEMV test rc $?" >> $S
timeout 60 $B/cuda_backend --test-threads=1 --nocapture --exact tma_decode_chain_matches_cpu >> $OUT/tests.log 2>&1; echo "TMA chain test rc $?" >> $S
grep -E "test result|panicked|FAILED|gpu tokens" $OUT/tests.log | head -20 >> $S
passed() { grep -q "^test $1 \.\.\. " $OUT/tests.log && ! grep -q "'$1' .*panicked" $OUT/tests.log; }
passed attention_groups_match_cpu || export VLA_ATTN_GROUPS=1
[ "${VLA_STREAMS:-2}" = 3 ] && { passed linear3_on_three_streams_eager_and_recorded_matches_cpu || export VLA_STREAMS=2; }
{ passed attention_matches_cpu && [ "${VLA_DECODE_CHAIN:-1}" = 1 ]; } || export VLA_ATTN_EARLY_KV=0
# The whole policy against the golden tokens: the newest default paths off if it fails.
{ passed cuda_policy_matches_cpu_dense && passed cuda_policy_matches_cpu_pruned; } || export VLA_ATTN_EARLY_KV=0 VLA_PDL_GEMM=0
passed every_gemm_tile_matches_cpu || export VLA_PDL_GEMM=0
{ passed prefill_mlp_handoff_matches_two_steps_and_cpu && passed tower_mlp_handoff_matches_two_steps_and_cpu; } || export VLA_MLP_HANDOFF=0
passed grouped_qkv_gemm_matches_cpu || export VLA_GEMM_GROUPED=0
echo "knobs: GROUPS=${VLA_ATTN_GROUPS:-2} STREAMS=${VLA_STREAMS:-2} CHAIN=${VLA_DECODE_CHAIN:-1} EARLY_KV=${VLA_ATTN_EARLY_KV:-1} PDL_GEMM=${VLA_PDL_GEMM:-0} HANDOFF=${VLA_MLP_HANDOFF:-1} GROUPED=${VLA_GEMM_GROUPED:-1} (left $(left))" >> $S
[ $(left) -gt 100 ] && { timeout $(( $(left) - 10 )) $B/vla-bench table3 --device cuda:0 --json $OUT/t3.json --markdown $OUT/t3.md > $OUT/t3.log 2>&1; echo "table3 rc $?" >> $S; }
[ $(left) -gt 50 ] && { VLA_TIMING_DECODE_ONLY=1 VLA_BENCH_OUT=$OUT/timing.md timeout $(( $(left) - 5 )) $B/cuda_backend --ignored --nocapture openvla7b > $OUT/timing.log 2>&1; echo "timing rc $?" >> $S; }
echo "end (left $(left))" >> $S; cat $S; cat $OUT/t3.md 2>/dev/null | head -30; grep -E "decode|GEMV|attention" $OUT/timing.log 2>/dev/null | head -20
# A device call brings back at most 8 files: past that, all but the summaries go into one archive.
if [ "$(find "$OUT" -type f | wc -l)" -gt 8 ]; then
  (cd "$OUT" && find . -type f ! -name 'summary*' ! -name files.tar.gz | tar czf files.tar.gz -T - --remove-files)
fi
