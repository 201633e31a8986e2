#!/bin/bash
# Two builds in one device call, for a change that is no knob (the grid barrier of d8acc1d, the
# decode attention's merge of 2026-12-24): the old build's cuda_backend, vla-bench and
# kernels.tar.gz in $OLD, the new one's in $NEW (default .device-ab/old and .device-ab/new; carry
# .device-ab). The new build's TESTS, then the 7B decode timing (decode part) of each entry of
# TIMINGS, the golden policies under each entry of POLICIES (new build), and table3 of each entry
# of TABLES. An entry is `old` or `new`, then optionally `:` and comma-separated knobs
# (`new:VLA_QKV_BALANCE=1`). Results in $OUT.
#   LIMIT=360 TIMINGS="old new new:VLA_QKV_BALANCE=1 old" TABLES="new old" bash .device-ab/ab.sh
T0=$(date +%s); left() { echo $(( ${LIMIT:-330} - ($(date +%s) - T0) )); }
export LD_LIBRARY_PATH=/usr/local/cuda/lib64:${LD_LIBRARY_PATH:-}
export VLA_REQUIRE_GPU=1 VLA_KERNEL_CACHE=/tmp/vla-kernels RUST_BACKTRACE=1
mkdir -p /tmp/vla-kernels
N=${NEW:-.device-ab/new}; O=${OLD:-.device-ab/old}
for d in $O $N; do tar xzf $d/kernels.tar.gz -C /tmp/vla-kernels; done
S=$OUT/summary.txt
(date -u; nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader) > $S
echo "old $(cat $O/COMMIT 2>/dev/null), new $(cat $N/COMMIT 2>/dev/null)" >> $S
timeout 240 $N/cuda_backend --test-threads=1 --exact norms_match_cpu > $OUT/tests.log 2>&1; echo "warm rc $?" >> $S
for t in ${TESTS:-pdl_decode_chain_matches_plain_and_cpu tma_decode_chain_matches_cpu chain_attention_matches_cpu tma_chain_attention_matches_unfused}; do
  timeout 60 $N/cuda_backend --test-threads=1 --nocapture --exact $t >> $OUT/tests.log 2>&1; echo "$t rc $?" >> $S
done
# An entry's build directory, its knobs (X=1 where none, so `env` has an argument) and a file name.
bin_of() { case ${1%%:*} in old) echo $O ;; *) echo $N ;; esac; }
knobs_of() { local k=${1#*:}; [ "$k" = "$1" ] && k=X=1; echo ${k//,/ }; }
name_of() { echo "$1" | tr ':,=' '_+.'; }
i=0
for e in ${TIMINGS:-old new old}; do
  i=$((i + 1)); n=$i-$(name_of $e)
  [ $(left) -lt 30 ] && { echo "timing $e skipped (left $(left))" >> $S; continue; }
  env $(knobs_of $e) VLA_TIMING_DECODE_ONLY=1 timeout 60 $(bin_of $e)/cuda_backend --ignored --nocapture openvla7b > $OUT/tm-$n.log 2>&1
  echo "== timing $e rc $? (left $(left))" >> $S
  grep -E "decode step \(CUDA graph replay\):|graph .* µs/layer|layer parts|attention prefill|attention towers" $OUT/tm-$n.log | cut -c1-400 >> $S
done
for e in ${POLICIES:-new}; do
  [ $(left) -lt 60 ] && { echo "policies $e skipped" >> $S; continue; }
  n=$(name_of $e)
  env $(knobs_of $e) timeout 120 $(bin_of $e)/cuda_backend --test-threads=1 --nocapture --exact cuda_policy_matches_cpu_dense cuda_policy_matches_cpu_pruned > $OUT/pol-$n.log 2>&1
  echo "== policies $e rc $?" >> $S
  grep -E "^test |test result|gpu tokens" $OUT/pol-$n.log | head -12 >> $S
done
for e in ${TABLES:-new old}; do
  [ $(left) -lt 45 ] && { echo "table3 $e skipped (left $(left))" >> $S; continue; }
  n=$(name_of $e)
  env $(knobs_of $e) timeout 90 $(bin_of $e)/vla-bench table3 --device cuda:0 --json $OUT/t3-$n.json --markdown $OUT/t3-$n.md > $OUT/t3-$n.log 2>&1
  echo "== table3 $e rc $? (left $(left))" >> $S
  sed -n '/^| row | params (B) | LLM/,/^$/p' $OUT/t3-$n.md >> $S
  sed -n '/^| row | params (B) | width/,/^$/p' $OUT/t3-$n.md >> $S
done
echo "end (left $(left))" >> $S
tail -c 9000 $S
# A device call brings back at most 8 files: past that, all but the summaries go into one archive.
if [ "$(find "$OUT" -type f | wc -l)" -gt 8 ]; then
  (cd "$OUT" && find . -type f ! -name 'summary*' ! -name files.tar.gz | tar czf files.tar.gz -T - --remove-files)
fi
