#!/bin/bash
# Run 29, call 5 (from the repository root, carrying .device-bin built at the commit that widened
# RMSNorm's and argmax's batches of loads to 16): the whole GPU suite, table3 twice and
# table4 with the defaults, then Nsight Compute's durations of those kernels in one eager
# width-70 % action (against calls 3 and 4).
export LD_LIBRARY_PATH=/usr/local/cuda/lib64:${LD_LIBRARY_PATH:-} PATH=/usr/local/cuda/bin:$PATH
export VLA_REQUIRE_GPU=1 VLA_KERNEL_CACHE=/tmp/vla-kernels RUST_BACKTRACE=1
S=$OUT/summary.txt; B=.device-bin; W=$(mktemp -d)
(date -u; nvidia-smi --query-gpu=name,driver_version --format=csv,noheader; cat $B/COMMIT) > $S 2>&1
mkdir -p /tmp/vla-kernels && tar xzf $B/kernels.tar.gz -C /tmp/vla-kernels
timeout 300 $B/cuda_backend --test-threads=1 > $W/tests.log 2>&1
echo "GPU suite rc $?" >> $S; grep -E "test result|panicked|FAILED|failed" $W/tests.log >> $S
for n in 1 2; do
  timeout 60 $B/vla-bench table3 --device cuda:0 --json $W/t3-$n.json --markdown $W/t3-$n.md > $W/t3-$n.log 2>&1
  echo "== table3 $n (rc $?)" >> $S
  sed -n '/^| row | params (B) | LLM/,/^$/p' $W/t3-$n.md | cut -d'|' -f2,6,13 >> $S
  sed -n '/^| row | tower 0/,/^$/p' $W/t3-$n.md | cut -d'|' -f2,5,7,8,15 >> $S
  sed -n '/^| row | params (B) | width/,/^$/p' $W/t3-$n.md | cut -d'|' -f2,6 >> $S
done
timeout 60 $B/vla-bench table4 --device cuda:0 --json $W/t4.json --markdown $W/t4.md > $W/t4.log 2>&1
echo "== table4 (rc $?)" >> $S; sed -n '/^| row | params (B) | LLM/,/^$/p' $W/t4.md | cut -d'|' -f2,3,6,13 >> $S
python3 kernels/scripts/width_configs.py $W
VLA_CUDA_GRAPHS=0 VLA_GEMM_AUTOTUNE=0 timeout 80 ncu --clock-control none --cache-control none --csv --page raw \
  --metrics gpu__time_duration.sum --kernel-name 'regex:^(rms_norm|layer_norm|embed|argmax|attn_tc16|to_bf16)' \
  --launch-count 400 --log-file $W/ncu-w70.csv $B/vla-bench synthetic $W/w70.json --device cuda:0 --runs 1 --warmup 0 > $W/ncu-w70.log 2>&1
echo "== ncu w70 rc $?" >> $S
(cd $W && tar czf $OUT/files.tar.gz t3-* t4* tests.log ncu-*)
tail -c 6000 $S
