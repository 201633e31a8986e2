#!/bin/bash
# Run 30, call 2 (from the repository root, carrying .device-ab: old = 1a9eb76's vla-bench and kernel
# cache, new = 29c686c's build: the TMA GEMM's weights issued before the programmatic wait, the
# prefill attention writing o's operand): the new build's whole GPU suite, the products' tests with
# VLA_PDL_GEMM=1 (the only setting under which the early weights can overlap the kernel before),
# then table3: new with the defaults, with VLA_PDL_GEMM=1 and with VLA_ATTN_OPERAND=0, old with the
# defaults and with VLA_PDL_GEMM=1.
T0=$(date +%s); left() { echo $(( ${LIMIT:-560} - ($(date +%s) - T0) )); }
export LD_LIBRARY_PATH=/usr/local/cuda/lib64:${LD_LIBRARY_PATH:-} PATH=/usr/local/cuda/bin:$PATH
export VLA_REQUIRE_GPU=1 VLA_KERNEL_CACHE=/tmp/vla-kernels RUST_BACKTRACE=1
N=.device-ab/new; O=.device-ab/old; S=$OUT/summary.txt; W=$(mktemp -d)
mkdir -p /tmp/vla-kernels && for d in $O $N; do tar xzf $d/kernels.tar.gz -C /tmp/vla-kernels; done
(date -u; nvidia-smi --query-gpu=name,driver_version --format=csv,noheader; echo "old $(cat $O/COMMIT) new $(cat $N/COMMIT)") > $S 2>&1
timeout 240 $N/cuda_backend --test-threads=1 > $W/tests.log 2>&1
echo "GPU suite rc $? (left $(left))" >> $S; grep -E "test result|panicked|FAILED|failed" $W/tests.log >> $S
VLA_PDL_GEMM=1 timeout 120 $N/cuda_backend --test-threads=1 --exact every_gemm_tile_matches_cpu \
  prefill_mlp_handoff_matches_two_steps_and_cpu grouped_qkv_gemm_matches_cpu prefill_attention_on_bf16_rows_matches_f32_bits \
  cuda_policy_matches_cpu_dense cuda_policy_matches_cpu_pruned phased_action_matches_cpu_and_tiles_its_span > $W/tests-pdl.log 2>&1
echo "VLA_PDL_GEMM=1 tests rc $? (left $(left))" >> $S; grep -E "^test |test result|panicked" $W/tests-pdl.log >> $S
for e in new new:VLA_PDL_GEMM=1 old new:VLA_ATTN_OPERAND=0 old:VLA_PDL_GEMM=1; do
  [ $(left) -lt 40 ] && { echo "table3 $e skipped (left $(left))" >> $S; continue; }
  b=${e%%:*}; k=${e#*:}; [ "$k" = "$e" ] && k=X=1; n=$(echo $e | tr ':=' '_.')
  env $k timeout 60 .device-ab/$b/vla-bench table3 --device cuda:0 --json $W/t3-$n.json --markdown $W/t3-$n.md > $W/t3-$n.log 2>&1
  echo "== table3 $e (rc $?, left $(left))" >> $S
  sed -n '/^| row | params (B) | LLM/,/^$/p' $W/t3-$n.md | cut -d'|' -f2,6,13 >> $S
  sed -n '/^| row | tower 0/,/^$/p' $W/t3-$n.md | cut -d'|' -f2,7,8,15 >> $S
  sed -n '/^| row | params (B) | width/,/^$/p' $W/t3-$n.md | cut -d'|' -f2,6 >> $S
done
(cd $W && tar czf $OUT/files.tar.gz t3-* tests*.log)
tail -c 7000 $S
