#!/bin/bash
# Nsight Compute's full section set over chosen kernels of one action (`vla-bench synthetic`, one
# run, no warm-up): PROFILES is a space-separated list of CONFIG:REGEX:COUNT, CONFIG one of full (the
# 7B), w50, w70 (uniform width-pruned variants, as device-profile.sh makes them), REGEX a kernel
# name pattern, COUNT the launches of it to profile (the first ones: towers, then prefill, then
# decode). Expects .device-bin/ from build-device-bin.sh; writes $OUT/ncu-N-details.csv.gz and
# $OUT/ncu-N-raw.csv.gz per profile (N its position). LIMIT bounds the time (default 200 s).
# Caches flushed before each profiled launch, clocks unlocked, as device-gemm.sh does.
T0=$(date +%s); left() { echo $(( ${LIMIT:-200} - ($(date +%s) - T0) )); }
B=.device-bin; S=$OUT/summary.txt
export PATH=/usr/local/cuda/bin:$PATH LD_LIBRARY_PATH=/usr/local/cuda/lib64 VLA_KERNEL_CACHE=/tmp/vla-kernels
[ -f $B/kernels.tar.gz ] && mkdir -p /tmp/vla-kernels && tar xzf $B/kernels.tar.gz -C /tmp/vla-kernels
(date -u; nvidia-smi --query-gpu=name,driver_version --format=csv,noheader; cat $B/COMMIT 2>/dev/null) >> $S
W=$(mktemp -d)
python3 kernels/scripts/width_configs.py "$W"
n=0
for spec in ${PROFILES:-full:^attn_tc2?_d128\$:1}; do
  n=$((n + 1)); IFS=: read -r cfg re count <<< "$spec"
  [ $(left) -lt 40 ] && { echo "== $n $spec skipped (left $(left))" >> $S; continue; }
  timeout $(( $(left) - 15 )) ncu --set full --cache-control all --clock-control none --kernel-name "regex:$re" \
    --launch-count "$count" -o $W/p$n $B/vla-bench synthetic $W/$cfg.json --device cuda:0 --runs 1 --warmup 0 > $W/p$n.log 2>&1
  echo "== $n $spec: ncu rc $? (left $(left))" >> $S; grep "==PROF==\|==ERROR==" $W/p$n.log | tail -2 >> $S
  ncu --import $W/p$n.ncu-rep --csv --page details 2>/dev/null | gzip > $OUT/ncu-$n-details.csv.gz
  ncu --import $W/p$n.ncu-rep --csv --page raw 2>/dev/null | gzip > $OUT/ncu-$n-raw.csv.gz
done
echo "end (left $(left))" >> $S; cat $S
# A device call brings back at most 8 files: past that, all but the summaries go into one archive.
if [ "$(find "$OUT" -type f | wc -l)" -gt 8 ]; then
  (cd "$OUT" && find . -type f ! -name 'summary*' ! -name files.tar.gz | tar czf files.tar.gz -T - --remove-files)
fi
