#!/bin/bash
# Run 23, call 1: vector GEMM epilogues (new) against the build before (old), one machine.
T0=$(date +%s)
export LD_LIBRARY_PATH=/usr/local/cuda/lib64:${LD_LIBRARY_PATH:-} VLA_REQUIRE_GPU=1 VLA_KERNEL_CACHE=/tmp/vla-kernels
mkdir -p /tmp/vla-kernels $OUT/ab
for d in old new; do tar xzf .device-ab/$d/kernels.tar.gz -C /tmp/vla-kernels; done
S=$OUT/s.txt; (date -u; nvidia-smi --query-gpu=name,driver_version --format=csv,noheader) > $S
SH="--shape 280x3840x4096 --shape 280x4096x1280 --shape 280x3302x4096:dual --shape 280x4096x3302 --shape 280x6144x4096 --shape 280x4096x2048 --shape 280x5504x4096:dual --shape 280x4096x5504 --shape 280x4096x4096 --shape 261x1024x4096 --shape 256x4304x1152"
for d in new old; do
  timeout 110 .device-ab/$d/vla-bench gemm --device cuda:0 $SH --markdown $OUT/gemm-$d.md --json $OUT/gemm-$d.json > $OUT/gemm-$d.log 2>&1
  echo "gemm $d rc $? at $(( $(date +%s) - T0 )) s" >> $S
  grep "^| 2" $OUT/gemm-$d.md | cut -d'|' -f2,4,5,7,9 >> $S
done
OUT=$OUT/ab NEW=.device-ab/new OLD=.device-ab/old LIMIT=$(( 540 - ($(date +%s) - T0) )) \
  TESTS="every_gemm_tile_matches_cpu prefill_mlp_handoff_matches_two_steps_and_cpu tower_mlp_handoff_matches_two_steps_and_cpu grouped_qkv_gemm_matches_cpu cluster_gemm_tiles_match_cpu linear_matches_cpu" \
  TIMINGS="old new" POLICIES="new" TABLES="new old new old" bash .device-ab/ab.sh
cat $OUT/ab/summary.txt >> $S
echo "end at $(( $(date +%s) - T0 )) s" >> $S
