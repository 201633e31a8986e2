#!/bin/bash
# Run 23, call 4: the 256-row swapped tile (new) against 7a22968 (old), one machine.
T0=$(date +%s)
export LD_LIBRARY_PATH=/usr/local/cuda/lib64:${LD_LIBRARY_PATH:-} VLA_REQUIRE_GPU=1 VLA_KERNEL_CACHE=/tmp/vla-kernels
mkdir -p /tmp/vla-kernels $OUT/ab
for d in old new; do tar xzf .device-ab/$d/kernels.tar.gz -C /tmp/vla-kernels; done
S=$OUT/s.txt; (date -u; nvidia-smi --query-gpu=name,driver_version --format=csv,noheader) > $S
SH="--shape 280x5504x4096:dual --shape 280x11008x4096:dual --shape 280x7705x4096:dual --shape 280x3302x4096:dual --shape 280x6144x4096 --shape 280x4096x4096 --shape 280x4096x11008"
timeout 100 .device-ab/new/vla-bench gemm --device cuda:0 $SH --markdown $OUT/gemm-new.md --json $OUT/gemm-new.json > $OUT/gemm-new.log 2>&1
echo "gemm new rc $? at $(( $(date +%s) - T0 )) s" >> $S
grep "^| 2" $OUT/gemm-new.md | cut -d'|' -f2,4,5,7,9 >> $S
grep -o "^- [0-9x:a-z]*\|tmatw_96 [0-9]* % ([0-9]*)\|tmat_96 [0-9]* % ([0-9]*)\|tmat_144 [0-9]* % ([0-9]*)" $OUT/gemm-new.md | paste -sd" " >> $S
OUT=$OUT/ab NEW=.device-ab/new OLD=.device-ab/old LIMIT=$(( 330 - ($(date +%s) - T0) )) \
  TESTS="every_gemm_tile_matches_cpu prefill_mlp_handoff_matches_two_steps_and_cpu tower_mlp_handoff_matches_two_steps_and_cpu grouped_qkv_gemm_matches_cpu linear_matches_cpu" \
  TIMINGS="old new" POLICIES="new" TABLES="new old new old" bash .device-ab/ab.sh
timeout 90 .device-ab/new/vla-bench table4 --device cuda:0 --json $OUT/t4-new.json --markdown $OUT/t4-new.md > $OUT/t4.log 2>&1
echo "table4 rc $? at $(( $(date +%s) - T0 )) s" >> $S
cd $OUT && cp ab/summary.txt summary-ab.txt && tar czf files.tar.gz ab gemm-new.json t4-new.json && rm -rf ab gemm-new.json gemm-new.log t4.log
cat s.txt; grep -v "^|---" summary-ab.txt | grep -v "tokens\|^test cuda" | cut -c1-220; grep "^| " t4-new.md | head -9 | cut -c1-120
