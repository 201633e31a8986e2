#!/bin/bash
# Run 23, call 2: the tmat epilogue's early residual reads (new) against the vector stores alone (old).
T0=$(date +%s)
export PATH=/usr/local/cuda/bin:$PATH LD_LIBRARY_PATH=/usr/local/cuda/lib64:${LD_LIBRARY_PATH:-} VLA_REQUIRE_GPU=1 VLA_KERNEL_CACHE=/tmp/vla-kernels
mkdir -p /tmp/vla-kernels $OUT/ab
for d in old new; do tar xzf .device-ab/$d/kernels.tar.gz -C /tmp/vla-kernels; done
S=$OUT/s.txt; (date -u; nvidia-smi --query-gpu=name,driver_version --format=csv,noheader) > $S
SH="--shape 280x3840x4096 --shape 280x4096x1280 --shape 280x3302x4096:dual --shape 280x4096x3302 --shape 280x6144x4096 --shape 280x4096x2048 --shape 280x5504x4096:dual --shape 280x4096x5504 --shape 280x4096x4096 --shape 261x1024x4096 --shape 256x4304x1152 --shape 261x3072x1024 --shape 261x4096x1024"
timeout 110 .device-ab/new/vla-bench gemm --device cuda:0 $SH --markdown $OUT/gemm-new.md --json $OUT/gemm-new.json > $OUT/gemm-new.log 2>&1
echo "gemm new rc $? at $(( $(date +%s) - T0 )) s" >> $S
grep "^| 2" $OUT/gemm-new.md | cut -d'|' -f2,4,5,7,9 >> $S
OUT=$OUT/ab NEW=.device-ab/new OLD=.device-ab/old LIMIT=$(( 400 - ($(date +%s) - T0) )) \
  TESTS="every_gemm_tile_matches_cpu prefill_mlp_handoff_matches_two_steps_and_cpu tower_mlp_handoff_matches_two_steps_and_cpu grouped_qkv_gemm_matches_cpu cluster_gemm_tiles_match_cpu linear_matches_cpu" \
  TIMINGS="old new" POLICIES="new" TABLES="new old new old new:VLA_PDL_GEMM=1" bash .device-ab/ab.sh
cat $OUT/ab/summary.txt >> $S
timeout 90 .device-ab/new/vla-bench table4 --device cuda:0 --json $OUT/t4-new.json --markdown $OUT/t4-new.md > $OUT/t4.log 2>&1
echo "table4 rc $? at $(( $(date +%s) - T0 )) s" >> $S; grep "^| " $OUT/t4-new.md | head -12 >> $S
for st in 280x4096x1280:tmat_72 256x4304x1152:tmat_96; do
  sh=${st%%:*}; tile=${st#*:}
  [ $(( $(date +%s) - T0 )) -gt 480 ] && break
  VLA_GEMM_AUTOTUNE=0 timeout 60 ncu --set full --cache-control all --clock-control none --kernel-name regex:'^(gemm_tmat_|nvjet|sm90|cutlass)' --launch-count 4 -o /tmp/p-$sh .device-ab/new/vla-bench gemm --device cuda:0 --shape $sh --tile $tile --runs 1 --warmup 0 --batch 1 > $OUT/ncu-$sh.log 2>&1
  echo "ncu $sh rc $? at $(( $(date +%s) - T0 )) s" >> $S
  ncu --import /tmp/p-$sh.ncu-rep --csv --page details 2>/dev/null | gzip > $OUT/ncu-$sh-details.csv.gz
done
echo "end at $(( $(date +%s) - T0 )) s" >> $S
