#!/bin/bash
# Run 30: never ran (the session got no machine); for the next session's first call. From
# the repository root, carrying .device-ab: old = 1a9eb76's vla-bench and kernel cache (the build
# before run 30's changes), new = a LEAN=1 build of the session's last commit (cuda_backend,
# vla-bench, kernels.tar.gz, COMMIT). It runs the session's new GPU tests and the golden policies
# (those with VLA_ATTN_OPERAND=1 too), table3 of new, old, new with VLA_ATTN_OPERAND=1 and new with
# VLA_PDL_GEMM=1 (the only setting under which the GEMM's early weights can overlap the kernel
# before), the products' tests under VLA_PDL_GEMM=1, the whole GPU suite as time allows, then
# table3 of old with VLA_PDL_GEMM=1. LIMIT (s, default 560) bounds it.
T0=$(date +%s); left() { echo $(( ${LIMIT:-560} - ($(date +%s) - T0) )); }
export LD_LIBRARY_PATH=/usr/local/cuda/lib64:${LD_LIBRARY_PATH:-} PATH=/usr/local/cuda/bin:$PATH
export VLA_REQUIRE_GPU=1 VLA_KERNEL_CACHE=/tmp/vla-kernels RUST_BACKTRACE=1
N=.device-ab/new; O=.device-ab/old; S=$OUT/summary.txt; W=$(mktemp -d)
mkdir -p /tmp/vla-kernels && for d in $O $N; do tar xzf $d/kernels.tar.gz -C /tmp/vla-kernels; done
(date -u; nvidia-smi --query-gpu=name,driver_version --format=csv,noheader; echo "old $(cat $O/COMMIT) new $(cat $N/COMMIT)") > $S 2>&1
# The session's new tests and the paths they touch first, then table3, then the whole suite.
timeout 150 $N/cuda_backend --test-threads=1 --exact pdl_gemm_launches_match_plain_bits \
  prefill_attention_writes_o_operand_with_the_conversions_bits cuda_policy_matches_cpu_dense cuda_policy_matches_cpu_pruned \
  norms_match_cpu embed_and_argmax_match_cpu > $W/tests-new.log 2>&1
echo "new tests rc $? (left $(left))" >> $S; grep -E "^test |test result|panicked" $W/tests-new.log >> $S
VLA_ATTN_OPERAND=1 timeout 100 $N/cuda_backend --test-threads=1 --exact cuda_policy_matches_cpu_dense \
  cuda_policy_matches_cpu_pruned phased_action_matches_cpu_and_tiles_its_span > $W/tests-operand.log 2>&1
echo "VLA_ATTN_OPERAND=1 tests rc $? (left $(left))" >> $S; grep -E "^test |test result|panicked" $W/tests-operand.log >> $S
t3() {
  local e=$1 b=${1%%:*} k=${1#*:} n=$(echo $1 | tr ':=' '_.')
  [ "$k" = "$e" ] && k=X=1
  [ $(left) -lt 40 ] && { echo "table3 $e skipped (left $(left))" >> $S; return; }
  env $k timeout 60 .device-ab/$b/vla-bench table3 --device cuda:0 --json $W/t3-$n.json --markdown $W/t3-$n.md > $W/t3-$n.log 2>&1
  echo "== table3 $e (rc $?, left $(left))" >> $S
  sed -n '/^| row | params (B) | LLM/,/^$/p' $W/t3-$n.md | cut -d'|' -f2,6,13 >> $S
  sed -n '/^| row | tower 0/,/^$/p' $W/t3-$n.md | cut -d'|' -f2,7,8,15 >> $S
  sed -n '/^| row | params (B) | width/,/^$/p' $W/t3-$n.md | cut -d'|' -f2,6,7 >> $S
}
for e in new old new:VLA_ATTN_OPERAND=1 new:VLA_PDL_GEMM=1; do t3 $e; done
VLA_PDL_GEMM=1 timeout 100 $N/cuda_backend --test-threads=1 --exact every_gemm_tile_matches_cpu \
  prefill_mlp_handoff_matches_two_steps_and_cpu grouped_qkv_gemm_matches_cpu prefill_attention_on_bf16_rows_matches_f32_bits \
  cuda_policy_matches_cpu_dense cuda_policy_matches_cpu_pruned phased_action_matches_cpu_and_tiles_its_span > $W/tests-pdl.log 2>&1
echo "VLA_PDL_GEMM=1 tests rc $? (left $(left))" >> $S; grep -E "^test |test result|panicked" $W/tests-pdl.log >> $S
[ $(left) -gt 150 ] && { timeout $(( $(left) - 60 )) $N/cuda_backend --test-threads=1 > $W/tests.log 2>&1
  echo "GPU suite rc $? (left $(left))" >> $S; grep -E "test result|panicked|FAILED|failed" $W/tests.log >> $S; }
for e in old:VLA_PDL_GEMM=1; do t3 $e; done
(cd $W && tar czf $OUT/files.tar.gz t3-* tests*.log)
tail -c 7000 $S
