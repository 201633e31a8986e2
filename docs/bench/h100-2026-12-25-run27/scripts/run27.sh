#!/bin/bash
# Run 27's final call: the whole GPU suite, the 7B and pruned-layer decode timings, table3 three
# times (the tuner's tower choices logged), table4 (run 24's final script, then the timings).
T0=$(date +%s); R=$OUT
bash docs/bench/h100-2026-12-24-run24/scripts/run24f.sh
export LD_LIBRARY_PATH=/usr/local/cuda/lib64:${LD_LIBRARY_PATH:-} VLA_KERNEL_CACHE=/tmp/vla-kernels VLA_REQUIRE_GPU=1
VLA_TIMING_DECODE_ONLY=1 timeout 90 .device-bin/cuda_backend --ignored --nocapture openvla7b > $R/timing.log 2>&1
echo "timing rc $? at $(( $(date +%s) - T0 )) s" >> $R/s.txt
grep -E "decode|layer parts" $R/timing.log | cut -c1-400
tail -3 $R/s.txt
