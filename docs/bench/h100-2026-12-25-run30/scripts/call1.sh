#!/bin/bash
# Run 30, call 1 (from the repository root, carrying .device-bin built at 1a9eb76): the whole
# GPU suite (the widened norm and gather tests first ran here), then table3 once.
export LD_LIBRARY_PATH=/usr/local/cuda/lib64:${LD_LIBRARY_PATH:-} PATH=/usr/local/cuda/bin:$PATH
export VLA_REQUIRE_GPU=1 VLA_KERNEL_CACHE=/tmp/vla-kernels RUST_BACKTRACE=1
S=$OUT/summary.txt; B=.device-bin; W=$(mktemp -d)
(date -u; nvidia-smi --query-gpu=name,driver_version --format=csv,noheader; cat $B/COMMIT) > $S 2>&1
mkdir -p /tmp/vla-kernels && tar xzf $B/kernels.tar.gz -C /tmp/vla-kernels
timeout 200 $B/cuda_backend --test-threads=1 > $W/tests.log 2>&1
echo "GPU suite rc $?" >> $S; grep -E "test result|panicked|FAILED|failed|norms_match|embed_and" $W/tests.log >> $S
timeout 60 $B/vla-bench table3 --device cuda:0 --json $W/t3.json --markdown $W/t3.md > $W/t3.log 2>&1
echo "== table3 (rc $?)" >> $S
sed -n '/^| row | params (B) | LLM/,/^$/p' $W/t3.md | cut -d'|' -f2,6,13 >> $S
sed -n '/^| row | params (B) | width/,/^$/p' $W/t3.md | cut -d'|' -f2,6 >> $S
(cd $W && tar czf $OUT/files.tar.gz t3* tests.log)
cat $S
