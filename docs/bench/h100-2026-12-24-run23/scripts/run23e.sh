#!/bin/bash
# Run 23, call 5 (H100): the 256-row swapped tile's build, its GEMM tests, table3 twice, table4.
export LD_LIBRARY_PATH=/usr/local/cuda/lib64:${LD_LIBRARY_PATH:-} VLA_REQUIRE_GPU=1 VLA_KERNEL_CACHE=/tmp/vla-kernels
mkdir -p $OUT/ab
OUT=$OUT/ab NEW=.device-ab/new OLD=.device-ab/new LIMIT=170 \
  TESTS="every_gemm_tile_matches_cpu prefill_mlp_handoff_matches_two_steps_and_cpu tower_mlp_handoff_matches_two_steps_and_cpu grouped_qkv_gemm_matches_cpu linear_matches_cpu" \
  TIMINGS="new" POLICIES="new" TABLES="new new" bash .device-ab/ab.sh > /dev/null 2>&1
timeout 60 .device-ab/new/vla-bench table4 --device cuda:0 --json $OUT/t4.json --markdown $OUT/t4.md > $OUT/t4.log 2>&1; echo "table4 rc $?" >> $OUT/ab/summary.txt
cd $OUT && cp ab/summary.txt summary-ab.txt && tar czf files.tar.gz ab t4.json && rm -rf ab t4.json t4.log
grep -v "^|---" summary-ab.txt | grep -v "tokens\|^test cuda\|attention" | cut -c1-200; grep "^| " t4.md | head -9 | cut -c1-110
