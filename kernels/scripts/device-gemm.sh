#!/bin/bash
# The GEMM tiles on their own: `vla-bench gemm` over the 7B prefill's and the towers' shapes (every
# tile, the cluster tiles included, against cuBLAS), then Nsight Compute's full section set over one
# launch of each tile and of cuBLAS at SHAPES (default: the prefill's q/k/v/o, its down and DINOv2's
# fc1). Expects .device-bin/ from build-device-bin.sh; writes $OUT/gemm.md, gemm.json and the
# profile's details and raw pages (gzip CSV). LIMIT bounds the time (default 240 s).
T0=$(date +%s); left() { echo $(( ${LIMIT:-240} - ($(date +%s) - T0) )); }
B=.device-bin; S=$OUT/summary.txt
export PATH=/usr/local/cuda/bin:$PATH LD_LIBRARY_PATH=/usr/local/cuda/lib64 VLA_KERNEL_CACHE=/tmp/vla-kernels VLA_GEMM_CLUSTER=${VLA_GEMM_CLUSTER:-1}
[ -f $B/kernels.tar.gz ] && mkdir -p /tmp/vla-kernels && tar xzf $B/kernels.tar.gz -C /tmp/vla-kernels
(date -u; nvidia-smi --query-gpu=name,driver_version --format=csv,noheader; cat $B/COMMIT 2>/dev/null) > $S
timeout $(( $(left) - 20 )) $B/vla-bench gemm --device cuda:0 --json $OUT/gemm.json > $OUT/gemm.md 2> $OUT/gemm.log
echo "sweep rc $? (left $(left))" >> $S
W=$(mktemp -d); args=""
for s in $(echo "${SHAPES:-280x4096x4096,280x4096x11008,261x4096x1024}" | tr , ' '); do args="$args --shape $s"; done
if [ $(left) -gt 40 ]; then
  # One launch per tile (no tuning pass, one sample, no warm-up); caches flushed before each.
  VLA_GEMM_AUTOTUNE=0 timeout $(( $(left) - 15 )) ncu --set full --cache-control all --clock-control none \
    --kernel-name regex:'^(gemm|nvjet|sm90|cutlass)' --launch-count ${LAUNCHES:-200} -o $W/gemm \
    $B/vla-bench gemm --device cuda:0 $args --runs 1 --warmup 0 --batch 1 > $W/ncu.log 2>&1
  echo "ncu rc $? (left $(left))" >> $S; tail -3 $W/ncu.log >> $S
  ncu --import $W/gemm.ncu-rep --csv --page details 2>/dev/null | gzip > $OUT/ncu-details.csv.gz
  ncu --import $W/gemm.ncu-rep --csv --page raw 2>/dev/null | gzip > $OUT/ncu-raw.csv.gz
fi
echo "end (left $(left))" >> $S; cat $S; cat $OUT/gemm.md
# A device call brings back at most 8 files: past that, all but the summaries go into one archive.
if [ "$(find "$OUT" -type f | wc -l)" -gt 8 ]; then
  (cd "$OUT" && find . -type f ! -name 'summary*' ! -name files.tar.gz | tar czf files.tar.gz -T - --remove-files)
fi
