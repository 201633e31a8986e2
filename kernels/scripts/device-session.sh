#!/bin/bash
# One device call for a whole session's checks, bounded by time (LIMIT seconds, default 570): the
# GPU tests; the 7B timings under each launch variant (VLA_PDL, VLA_DECODE_CHAIN); table4 and
# table3 under the fastest variant; the HF peer; memcheck of the test binary with what time is left.
# Results in $OUT (at most 8 files come back). Expects .device-bin/ from build-device-bin.sh.
# PHASES (comma list, default all: tests,timing,table3,table4,floor1,run,peer,memcheck) picks phases, so a
# second call on the still-warm machine can do what the first had no time for, e.g.
#   PHASES=table4,peer,memcheck VLA_PDL=1 VLA_DECODE_CHAIN=1 PEER_MODES=static-compile LIMIT=560 \
#     bash .device-bin/session.sh
# PEER_VARIANTS passes --compile-variants to the peer (torch.compile modes, tried in order).
# (without the tests and timing phases the knobs are the ones given).
T0=$(date +%s); left() { echo $(( ${LIMIT:-570} - ($(date +%s) - T0) )); }
export LD_LIBRARY_PATH=/usr/local/cuda/lib64:${LD_LIBRARY_PATH:-}
export VLA_REQUIRE_GPU=1 VLA_KERNEL_CACHE=/tmp/vla-kernels RUST_BACKTRACE=1
# Kernels compiled on the development machine (build-device-bin.sh), if it could: no NVRTC here.
[ -f .device-bin/kernels.tar.gz ] && mkdir -p /tmp/vla-kernels && tar xzf .device-bin/kernels.tar.gz -C /tmp/vla-kernels
# Scratch logs (what does not come back in $OUT), apart for each call.
W=$(mktemp -d)
B=.device-bin; S=$OUT/summary.txt
on() { [[ ",${PHASES:-tests,timing,table3,table4,floor1,run,peer,memcheck}," == *",$1,"* ]]; }
(date -u; nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader) > $S
if on tests; then
echo "== tests (left $(left))" >> $S
# The decode chain's test first and bounded (its grid barrier spans blocks; a stuck one traps in 4 s):
# the chain stays off for everything after it unless the test passed.
# A cheap test first fills the kernel cache: a cold machine spends more than 40 s in NVRTC (run 13),
# which must not count against the chain test's bound.
timeout 240 $B/cuda_backend --test-threads=1 --nocapture --exact norms_match_cpu > $OUT/tests.log 2>&1
timeout 40 $B/cuda_backend --test-threads=1 --nocapture --exact pdl_decode_chain_matches_plain_and_cpu >> $OUT/tests.log 2>&1; rc=$?
echo "decode chain test rc $rc" >> $S; [ $rc = 0 ] || export VLA_DECODE_CHAIN=0
TT=$(left); TT=$(( TT > 220 ? 200 : TT - 20 ))
timeout $TT $B/cuda_backend --test-threads=1 --nocapture --skip cluster_gemm_tiles_match_cpu --skip pdl_decode_chain_matches_plain_and_cpu --skip tma_gemv_matches_cpu --skip tma_decode_chain_matches_cpu --skip tma_chain_attention_matches_unfused --skip chain_attention_matches_cpu >> $OUT/tests.log 2>&1; echo "tests rc $?" >> $S
grep -E "test result|panicked|FAILED|gpu tokens" $OUT/tests.log | head -20 >> $S
# The cluster GEMM tiles apart and bounded (their barriers span blocks; a stuck one traps in 4 s):
# memcheck covers them if they passed. They stay out of the tile choice unless VLA_GEMM_CLUSTER=1 is
# given (run 10: slower than the plain TMA tiles at every shape; the 7B timing's sweep still times them).
timeout 60 $B/cuda_backend --test-threads=1 --nocapture --exact cluster_gemm_tiles_match_cpu >> $OUT/tests.log 2>&1; rc=$?
echo "cluster tiles rc $rc" >> $S; [ $rc = 0 ] && CLUSTER_OK=1
# The TMA GEMV apart and bounded too (its stage waits trap after 4 s, which would poison every test
# after it in one process); then, if it passed, its timing against the FMA GEMV (GEMV_TMA_TIMING=0:
# not). VLA_GEMV_TMA stays as given (off by default) for everything after.
timeout 60 $B/cuda_backend --test-threads=1 --nocapture --exact tma_gemv_matches_cpu >> $OUT/tests.log 2>&1; rc=$?
echo "TMA GEMV test rc $rc" >> $S
# The TMA decode chain apart and bounded for the same reason; VLA_CHAIN_TMA stays as given.
timeout 60 $B/cuda_backend --test-threads=1 --nocapture --exact tma_decode_chain_matches_cpu >> $OUT/tests.log 2>&1
echo "TMA chain test rc $?" >> $S
timeout 60 $B/cuda_backend --test-threads=1 --nocapture --exact tma_chain_attention_matches_unfused >> $OUT/tests.log 2>&1
echo "TMA chain attention test rc $?" >> $S
timeout 60 $B/cuda_backend --test-threads=1 --nocapture --exact chain_attention_matches_cpu >> $OUT/tests.log 2>&1
echo "chain attention test rc $?" >> $S
if [ $rc = 0 ] && [ "${GEMV_TMA_TIMING:-1}" = 1 ] && [ $(left) -gt 300 ]; then
  timeout 90 $B/cuda_backend --test-threads=1 --nocapture --ignored --exact timing::gemv_tma_timing > $OUT/gemv-tma.log 2>&1
  echo "TMA GEMV timing rc $?" >> $S; grep -E "^(copy|GEMV)" $OUT/gemv-tma.log >> $S
fi
# Features new since the last device run stay off for the timings if their test did not run or
# panicked (with --nocapture the test's output splits its "... ok" line; a panic names the test).
passed() { grep -q "^test $1 \.\.\. " $OUT/tests.log && ! grep -q "'$1' .*panicked" $OUT/tests.log; }
passed fork_join_matches_cpu_eager_and_recorded || export VLA_STREAMS=1
[ "${VLA_STREAMS:-2}" = 3 ] && { passed linear3_on_three_streams_eager_and_recorded_matches_cpu || export VLA_STREAMS=2; }
passed rms_qkv_rope_matches_cpu || export VLA_ROPE_IN_GEMV=0
NO_PDL=0; passed pdl_decode_chain_matches_plain_and_cpu || NO_PDL=1
passed attention_split_matches_cpu && ATTN_SPLIT_OK=1
passed attention_groups_match_cpu || export VLA_ATTN_GROUPS=1
passed rms_qkv_rope_matches_cpu && passed pdl_decode_chain_matches_plain_and_cpu && BAL_OK=1
{ passed attention_matches_cpu && passed pdl_decode_chain_matches_plain_and_cpu; } || export VLA_ATTN_EARLY_KV=0
# The whole policy on the GPU against the golden tokens: both new default paths off if it fails.
policy_ok() { passed cuda_policy_matches_cpu_dense && passed cuda_policy_matches_cpu_pruned; }
policy_ok || export VLA_ATTN_EARLY_KV=0
{ policy_ok && passed every_gemm_tile_matches_cpu && passed linear3_on_three_streams_eager_and_recorded_matches_cpu; } || export VLA_PDL_GEMM=0
{ policy_ok && passed prefill_mlp_handoff_matches_two_steps_and_cpu && passed tower_mlp_handoff_matches_two_steps_and_cpu; } || export VLA_MLP_HANDOFF=0
{ policy_ok && passed grouped_qkv_gemm_matches_cpu; } || export VLA_GEMM_GROUPED=0
fi
echo "knobs: VLA_ATTN_GROUPS=${VLA_ATTN_GROUPS:-2} VLA_STREAMS=${VLA_STREAMS:-2} VLA_CHAIN_QKV=${VLA_CHAIN_QKV:-0} VLA_ROPE_IN_GEMV=${VLA_ROPE_IN_GEMV:-1} VLA_GEMM_CLUSTER=${VLA_GEMM_CLUSTER:-0} VLA_GEMV_U8=${VLA_GEMV_U8:-0} VLA_GEMV_BALANCE=${VLA_GEMV_BALANCE:-0} VLA_ATTN_EARLY_KV=${VLA_ATTN_EARLY_KV:-1} VLA_PDL_GEMM=${VLA_PDL_GEMM:-0} VLA_MLP_HANDOFF=${VLA_MLP_HANDOFF:-1} VLA_GEMM_GROUPED=${VLA_GEMM_GROUPED:-1} (PDL variants skipped: ${NO_PDL:-not tested}; chain: ${VLA_DECODE_CHAIN:-1})" >> $S
if on timing; then
best=""; best_ms=1e9; first=""
for v in "1 1" "1 0" "0 1" "0 0"; do
  [ -n "$first" ] && [ $(left) -lt 330 ] && continue  # keep time for table3
  [ $(left) -lt 100 ] && continue
  [ "${NO_PDL:-0}" = 1 ] && [ "${v%% *}" = 1 ] && continue
  [ "${VLA_DECODE_CHAIN:-1}" = 0 ] && [ "${v##* }" = 1 ] && continue
  set -- $v
  echo "== timing VLA_PDL=$1 VLA_DECODE_CHAIN=$2 (left $(left))" >> $S
  # The first run times everything (GEMM tile sweep included); the others only what they change.
  q=1; [ -z "$first" ] && q=0 && first="$1$2"
  VLA_TIMING_DECODE_ONLY=$q VLA_PDL=$1 VLA_DECODE_CHAIN=$2 VLA_BENCH_OUT=$W/timing-$1$2.md timeout 90 $B/cuda_backend --ignored --nocapture openvla7b > $W/timing$1$2.log 2>&1; echo "rc $?" >> $S
  grep -E "decode|GEMV" $W/timing$1$2.log >> $S
  ms=$(grep -oE "CUDA graph replay\): [0-9.]+" $W/timing$1$2.log | grep -oE "[0-9.]+$")
  [ -n "$ms" ] && awk "BEGIN{exit !($ms < $best_ms)}" && { best_ms=$ms; best="$1 $2"; }
done
cp $W/timing-$first.md $OUT/timing.md 2>/dev/null
# The key-split attention for the tables when its test passed and the 7B timing found it faster.
# (The 7B's 32 heads: each line's first cell.)
us() { grep -oE "attention prefill .*, $1: [0-9]+ heads [0-9.]+" $W/timing$first.log | grep -oE "[0-9.]+$"; }
a=$(us "one block per query tile"); b=$(us "split over the keys")
[ "${ATTN_SPLIT_OK:-0}" = 1 ] && [ -n "$a" ] && [ -n "$b" ] && awk "BEGIN{exit !($b < $a)}" && export VLA_ATTN_SPLIT=1
echo "attention prefill µs: unsplit ${a:-?}, split ${b:-?} -> VLA_ATTN_SPLIT=${VLA_ATTN_SPLIT:-0}" >> $S
# One key group per block instead of two when the 7B timing found it faster.
c=$(us "one block per query tile, one key group")
[ -n "$a" ] && [ -n "$c" ] && awk "BEGIN{exit !($c < $a)}" && export VLA_ATTN_GROUPS=1
echo "attention prefill µs: two key groups ${a:-?}, one ${c:-?} -> VLA_ATTN_GROUPS=${VLA_ATTN_GROUPS:-2}" >> $S
# The balanced task order of the decode GEMVs (VLA_GEMV_BALANCE, off by default) for the tables
# when its tests passed and the first timing found it faster on the width-70 % layer and no slower
# (within 0.2 %) on the 7B step.
if [ -z "${VLA_GEMV_BALANCE:-}" ]; then
  set -- $(grep -oE "by task order: consecutive \(this run's\) [0-9.]+ ms, balanced [0-9.]+" $W/timing$first.log | grep -oE "[0-9.]+")
  s7=${1:-}; b7=${2:-}
  set -- $(grep -E "^pruned decode layer, width 70 %" $W/timing$first.log | sed -nE 's/.*: graph ([0-9.]+) µs\/layer.*; ([0-9.]+) µs in the balanced task order.*/\1 \2/p')
  s70=${1:-}; b70=${2:-}
  [ "${BAL_OK:-0}" = 1 ] && [ -n "$b7" ] && [ -n "$b70" ] && awk "BEGIN{exit !($b70 < $s70 && $b7 <= 1.002 * $s7)}" && export VLA_GEMV_BALANCE=1
  echo "decode task order: 7B step ${s7:-?} ms, balanced ${b7:-?}; width-70 % layer ${s70:-?} µs, balanced ${b70:-?} -> VLA_GEMV_BALANCE=${VLA_GEMV_BALANCE:-0}" >> $S
fi
set -- ${best:-0 0}; export VLA_PDL=$1 VLA_DECODE_CHAIN=$2
echo "== fastest: VLA_PDL=$1 VLA_DECODE_CHAIN=$2 ($best_ms ms per graph step); tables with it" >> $S
else echo "== launch variant as given: VLA_PDL=${VLA_PDL:-1} VLA_DECODE_CHAIN=${VLA_DECODE_CHAIN:-1}" >> $S
fi
on table3 && [ $(left) -gt 160 ] && {
echo "== table3 (left $(left))" >> $S
timeout 150 $B/vla-bench table3 --device cuda:0 --json $OUT/t3.json --markdown $W/t3.md > $W/t3.log 2>&1; echo "table3 rc $?" >> $S
cat $W/t3.md >> $S 2>/dev/null; tail -3 $W/t3.log >> $S
}
on table4 && [ $(left) -gt 170 ] && {
echo "== table4 (left $(left))" >> $S
timeout 150 $B/vla-bench table4 --device cuda:0 --json $OUT/t4.json --markdown $W/t4.md > $W/t4.log 2>&1; echo "table4 rc $?" >> $S
cat $W/t4.md >> $S 2>/dev/null; tail -4 $W/t4.log >> $S
}
# table3 again with one reference GEMM per floor sample (VLA_FLOOR_BATCH=1, the floor of the runs
# before run 13, which counted each product's event and launch gaps): the two floors side by side.
on floor1 && [ $(left) -gt 200 ] && {
echo "== table3, VLA_FLOOR_BATCH=1 (left $(left))" >> $S
VLA_FLOOR_BATCH=1 timeout 150 $B/vla-bench table3 --device cuda:0 --json $OUT/t3-floor1.json --markdown $W/t3f.md > $W/t3f.log 2>&1; echo "table3 floor1 rc $?" >> $S
cat $W/t3f.md >> $S 2>/dev/null
}
on run && echo "== vla run (left $(left))" >> $S
on run && [ $(left) -gt 60 ] && (timeout 30 $B/vla demo --cache $W/vc >/dev/null 2>&1; timeout 30 $B/vla run --model $W/vc/tiny-seed0 --image tests/golden/images/scene_224.png --instruction "open the top drawer of the cabinet" --device cuda --json; echo "rc $?") 2>&1 | tail -3 >> $S
L=$(left); on peer || L=0; echo "== hf peer (left $L)" >> $S
[ $L -lt 200 ] && on memcheck && L=0  # memcheck first when time is short
# static-compile (minutes of torch.compile) only when there is time for it and for memcheck after.
MODES=sdpa; [ $L -gt 420 ] && MODES=sdpa,static-compile; MODES=${PEER_MODES:-$MODES}
if [ $L -gt 100 ]; then
  timeout $((L - 60)) python3 benches/peers/hf_openvla.py --modes $MODES ${PEER_VARIANTS:+--compile-variants $PEER_VARIANTS} --no-meta-check --budget-s $(( L > 300 ? L - 240 : 60 )) --json $OUT/hf.json > $W/peer.log 2>&1; echo "peer rc $?" >> $S
  tail -12 $W/peer.log >> $S
fi
L=$(left); on memcheck || L=0; echo "== memcheck (left $L)" >> $S
if [ $L -gt 40 ]; then
  MC_SKIP="--skip openvla7b"; [ "${CLUSTER_OK:-0}" = 1 ] || [ "${VLA_GEMM_CLUSTER:-0}" = 1 ] || MC_SKIP="$MC_SKIP --skip cluster_gemm_tiles_match_cpu"
  timeout $((L - 15)) compute-sanitizer --tool memcheck --error-exitcode 9 $B/cuda_backend --test-threads=1 $MC_SKIP > $W/memcheck.log 2>&1; echo "memcheck rc $?" >> $S
  grep -E "ERROR SUMMARY|test result|^test .* ok$|Invalid" $W/memcheck.log | tail -40 > $OUT/memcheck.txt
  tail -3 $W/memcheck.log >> $S
fi
echo "end (left $(left))" >> $S
tail -c 8000 $S
# A device call brings back at most 8 files: past that, all but the summaries go into one archive.
if [ "$(find "$OUT" -type f | wc -l)" -gt 8 ]; then
  (cd "$OUT" && find . -type f ! -name 'summary*' ! -name files.tar.gz | tar czf files.tar.gz -T - --remove-files)
fi
