#!/bin/bash
# Run 23, call 3 (H100): the whole GPU suite, table3 twice, table4, the narrow GEMMs, at 7a22968.
T0=$(date +%s); R=$OUT
mkdir -p $R/suite $R/ab
OUT=$R/suite PHASES=tests LIMIT=160 bash .device-bin/session.sh > $R/suite.log 2>&1
echo "suite rc $? at $(( $(date +%s) - T0 )) s" > $R/s.txt
export LD_LIBRARY_PATH=/usr/local/cuda/lib64:${LD_LIBRARY_PATH:-} VLA_KERNEL_CACHE=/tmp/vla-kernels
OUT=$R/ab NEW=.device-bin OLD=.device-bin LIMIT=200 TESTS="linear_matches_cpu" TIMINGS="new" POLICIES="new" TABLES="new new" bash .device-bin/ab.sh > /dev/null 2>&1
echo "ab at $(( $(date +%s) - T0 )) s" >> $R/s.txt
timeout 90 .device-bin/vla-bench table4 --device cuda:0 --json $R/t4.json --markdown $R/t4.md > $R/t4.log 2>&1
echo "table4 rc $? at $(( $(date +%s) - T0 )) s" >> $R/s.txt
SH="--shape 280x3840x4096 --shape 280x4096x1280 --shape 280x3302x4096:dual --shape 280x4096x3302 --shape 280x6144x4096 --shape 280x4096x2048 --shape 280x5504x4096:dual --shape 280x4096x5504 --shape 280x4096x4096 --shape 261x1024x4096 --shape 256x4304x1152 --shape 261x3072x1024 --shape 261x4096x1024"
timeout 110 .device-bin/vla-bench gemm --device cuda:0 $SH --markdown $R/gemm.md --json $R/gemm.json > $R/gemm.log 2>&1
echo "gemm rc $? at $(( $(date +%s) - T0 )) s" >> $R/s.txt
cd $R && cp ab/summary.txt summary-ab.txt; cp suite/summary.txt summary-suite.txt
tar czf files.tar.gz suite ab t4.* gemm.* suite.log && rm -rf suite ab t4.json t4.log gemm.json gemm.log suite.log
cat s.txt; grep -v "^|---" summary-suite.txt | cut -c1-200 | head -40; grep -v "^|---" summary-ab.txt | cut -c1-200; grep "^| " t4.md | head -10; grep "^| 2" gemm.md | cut -d'|' -f2,4,5,7,9
