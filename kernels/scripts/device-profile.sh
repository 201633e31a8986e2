#!/bin/bash
# Per-kernel durations and DRAM traffic of the decode steps, from Nsight Compute, for the full
# OpenVLA-7B and for uniform width-pruned variants of it (synthetic weights, one action each):
# which decode kernels fall short of the copy bandwidth, and by how much. Expects .device-bin/ from
# build-device-bin.sh; writes $OUT/ncu-<name>.csv (raw) and $OUT/profile.md (the summary).
# PROFILE (comma list of full, w50, w70; default all) picks the configurations; LIMIT bounds the time.
# ncu runs each kernel alone with cold caches (--cache-control all) and without programmatic
# launch overlap, so its durations are each kernel's own, without launch gaps.
T0=$(date +%s); left() { echo $(( ${LIMIT:-300} - ($(date +%s) - T0) )); }
export LD_LIBRARY_PATH=/usr/local/cuda/lib64:${LD_LIBRARY_PATH:-}
export VLA_KERNEL_CACHE=/tmp/vla-kernels VLA_CUDA_GRAPHS=0 VLA_GEMM_AUTOTUNE=0
# Kernels compiled on the development machine (build-device-bin.sh), if it could: no NVRTC here.
[ -f .device-bin/kernels.tar.gz ] && mkdir -p /tmp/vla-kernels && tar xzf .device-bin/kernels.tar.gz -C /tmp/vla-kernels
B=.device-bin; W=$(mktemp -d)
python3 kernels/scripts/width_configs.py "$W"
M=gpu__time_duration.sum,dram__bytes_read.sum,dram__bytes_write.sum,launch__grid_size,launch__block_size,launch__registers_per_thread,sm__warps_active.avg.pct_of_peak_sustained_active
for c in $(echo "${PROFILE:-full,w50,w70}" | tr , ' '); do
  [ $(left) -lt 60 ] && { echo "== $c skipped (left $(left))"; continue; }
  echo "== $c (left $(left))"
  # The first 330 matching launches: the prompt's embedding and the prefill's 64 norms, then about
  # 1.6 decode steps of the first action (about 165 launches each). GEMM and tower kernels do not match.
  timeout $(( $(left) - 20 )) ncu --clock-control none --cache-control all --csv --page raw --metrics $M \
    --kernel-name regex:'^(gemv|attn_decode|attn_combine|argmax|embed|rms_norm)' --launch-count 330 \
    --log-file $OUT/ncu-$c.csv $B/vla-bench synthetic $W/$c.json --device cuda:0 --runs 1 --warmup 0 > $W/$c.log 2>&1
  echo "ncu rc $?"; tail -2 $W/$c.log
done
python3 kernels/scripts/ncu_summary.py $OUT/ncu-*.csv > $OUT/profile.md; echo "summary rc $?"
cat $OUT/profile.md
# A device call brings back at most 8 files: past that, all but the summaries go into one archive.
if [ "$(find "$OUT" -type f | wc -l)" -gt 8 ]; then
  (cd "$OUT" && find . -type f ! -name 'summary*' ! -name files.tar.gz | tar czf files.tar.gz -T - --remove-files)
fi
