#!/bin/bash
# Two builds in one device call, for a change that is no knob (the grid barrier of d8acc1d): the
# old build's cuda_backend, vla-bench and kernels.tar.gz in $OLD, the new one's in $NEW (default
# .device-ab/old and .device-ab/new; carry .device-ab). The new build's chain tests, then the 7B
# decode timing (decode part) of old and new defaults and of the new fused chains, old again (the
# drift), the golden policies under the new paths, and table3 of each. Results in $OUT.
#   LIMIT=360 bash .device-ab/ab.sh
T0=$(date +%s); left() { echo $(( ${LIMIT:-330} - ($(date +%s) - T0) )); }
export LD_LIBRARY_PATH=/usr/local/cuda/lib64:${LD_LIBRARY_PATH:-}
export VLA_REQUIRE_GPU=1 VLA_KERNEL_CACHE=/tmp/vla-kernels RUST_BACKTRACE=1
mkdir -p /tmp/vla-kernels
for d in ${OLD:-.device-ab/old} ${NEW:-.device-ab/new}; do tar xzf $d/kernels.tar.gz -C /tmp/vla-kernels; done
S=$OUT/summary.txt; N=${NEW:-.device-ab/new}; O=${OLD:-.device-ab/old}
(date -u; nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader) > $S
timeout 240 $N/cuda_backend --test-threads=1 --exact norms_match_cpu > $OUT/tests.log 2>&1; echo "warm rc $?" >> $S
for t in pdl_decode_chain_matches_plain_and_cpu tma_decode_chain_matches_cpu chain_attention_matches_cpu tma_chain_attention_matches_unfused; do
  timeout 60 $N/cuda_backend --test-threads=1 --nocapture --exact $t >> $OUT/tests.log 2>&1; echo "$t rc $?" >> $S
done
tm() { # name bin knobs...
  local n=$1 b=$2; shift 2
  [ $(left) -lt 30 ] && { echo "$n skipped (left $(left))" >> $S; return; }
  env "$@" VLA_TIMING_DECODE_ONLY=1 timeout 60 $b/cuda_backend --ignored --nocapture openvla7b > $OUT/tm-$n.log 2>&1; echo "== timing $n rc $? (left $(left))" >> $S
  grep -E "decode step \(CUDA graph replay\):|graph .* µs/layer|layer parts" $OUT/tm-$n.log | cut -c1-400 >> $S
}
tm old $O X=1
tm new $N X=1
tm new-attn $N VLA_CHAIN_ATTN=1
tm new-attn-qkv $N VLA_CHAIN_ATTN=1 VLA_CHAIN_QKV=1
tm new-tma-attn $N VLA_CHAIN_TMA=1 VLA_CHAIN_TMA_ATTN=1
tm old2 $O X=1
pol() { # name knobs...
  local n=$1; shift
  [ $(left) -lt 60 ] && { echo "policies $n skipped" >> $S; return; }
  env "$@" timeout 120 $N/cuda_backend --test-threads=1 --nocapture --exact cuda_policy_matches_cpu_dense cuda_policy_matches_cpu_pruned > $OUT/pol-$n.log 2>&1; echo "== policies $n rc $?" >> $S
  grep -E "^test |test result|gpu tokens" $OUT/pol-$n.log | head -12 >> $S
}
pol new X=1
pol new-attn-qkv VLA_CHAIN_ATTN=1 VLA_CHAIN_QKV=1
pol new-attn VLA_CHAIN_ATTN=1
t3() { # name bin knobs...
  local n=$1 b=$2; shift 2
  [ $(left) -lt 45 ] && { echo "table3 $n skipped (left $(left))" >> $S; return; }
  env "$@" timeout 90 $b/vla-bench table3 --device cuda:0 --json $OUT/t3-$n.json --markdown $OUT/t3-$n.md > $OUT/t3-$n.log 2>&1; echo "== table3 $n rc $? (left $(left))" >> $S
  sed -n '/^| row | params (B) | LLM/,/^$/p' $OUT/t3-$n.md >> $S
  sed -n '/^| row | params (B) | width/,/^$/p' $OUT/t3-$n.md >> $S
}
t3 new $N X=1
t3 old $O X=1
t3 new-attn-qkv $N VLA_CHAIN_ATTN=1 VLA_CHAIN_QKV=1
t3 new-attn $N VLA_CHAIN_ATTN=1
echo "end (left $(left))" >> $S
tail -c 9000 $S
# A device call brings back at most 8 files: past that, all but the summaries go into one archive.
if [ "$(find "$OUT" -type f | wc -l)" -gt 8 ]; then
  (cd "$OUT" && find . -type f ! -name 'summary*' ! -name files.tar.gz | tar czf files.tar.gz -T - --remove-files)
fi
