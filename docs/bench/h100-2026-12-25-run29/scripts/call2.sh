#!/bin/bash
# Run 29, call 2 (from the repository root, carrying .device-bin): where width 70 %'s prefill goes
# and which start-prefetch setting the decode chain wants.
# 1. table3 under the two switches run 29's call 1 passed (VLA_ROPE_IN_GEMM=1 VLA_IMAGE_ON_DEVICE=1),
#    with the tracing at debug: every product shape's tuned tile and time;
# 2. table3 under those two with each start-prefetch setting, and with the RoPE switch off;
# 3. `vla-bench gemm` over the narrow prefill's products, the cluster tiles included;
# 4. Nsight Compute's duration of every launch of one eager width-70 % action (cost-model tiles).
export LD_LIBRARY_PATH=/usr/local/cuda/lib64:${LD_LIBRARY_PATH:-} PATH=/usr/local/cuda/bin:$PATH
export VLA_REQUIRE_GPU=1 VLA_KERNEL_CACHE=/tmp/vla-kernels
S=$OUT/summary.txt; B=.device-bin; W=$(mktemp -d)
(date -u; nvidia-smi --query-gpu=name,driver_version --format=csv,noheader; cat $B/COMMIT; which nsys ncu) > $S 2>&1
mkdir -p /tmp/vla-kernels && tar xzf $B/kernels.tar.gz -C /tmp/vla-kernels
t3() {  # name, env assignments (comma-separated, or -), vla-bench flags
  local n=$1 e=$2; shift 2
  local knobs=(); [ "$e" = - ] || IFS=, read -r -a knobs <<< "$e"
  env "${knobs[@]}" timeout 60 $B/vla-bench table3 --device cuda:0 --json $W/t3-$n.json --markdown $W/t3-$n.md "$@" > $W/t3-$n.log 2>&1
  echo "== table3 $n: $e $* (rc $?)" >> $S
  sed -n '/^| row | params (B) | LLM/,/^$/p' $W/t3-$n.md | cut -d'|' -f2,6,13 >> $S
  sed -n '/^| row | tower 0/,/^$/p' $W/t3-$n.md | cut -d'|' -f2,7,8,15 >> $S
  sed -n '/^| row | params (B) | width/,/^$/p' $W/t3-$n.md | cut -d'|' -f2,6 >> $S
}
R=VLA_ROPE_IN_GEMM=1,VLA_IMAGE_ON_DEVICE=1
t3 a $R,RUST_LOG=debug
grep -E "GEMM tuned" $W/t3-a.log | sed 's/\x1b\[[0-9;]*m//g' > $OUT/tuned.txt
t3 b $R,VLA_CHAIN_PREFETCH_MLP=1024
t3 c $R,VLA_CHAIN_PREFETCH_MLP=3072
t3 d $R,VLA_CHAIN_PREFETCH_MLP=2048,VLA_CHAIN_PREFETCH_DOWN=1024
t3 e $R,VLA_CHAIN_PREFETCH_MLP=2048,VLA_CHAIN_PREFETCH_QKV=1024
t3 f VLA_IMAGE_ON_DEVICE=1
t3 g $R
sh=""; for s in 280x3840x4096 280x1280x4096 280x4096x1280 280x3302x4096:dual 280x4096x3302 280x12288x4096 280x4096x4096 280x11008x4096:dual 280x4096x11008; do sh="$sh --shape $s"; done
VLA_GEMM_CLUSTER=1 timeout 90 $B/vla-bench gemm --device cuda:0 $sh --json $W/gemm.json > $OUT/gemm.md 2> $W/gemm.log
echo "== gemm rc $?" >> $S
python3 kernels/scripts/width_configs.py $W
VLA_CUDA_GRAPHS=0 VLA_GEMM_AUTOTUNE=0 timeout 100 ncu --clock-control none --cache-control none --csv --page raw \
  --metrics gpu__time_duration.sum,launch__grid_size --launch-count 900 --log-file $W/ncu-w70.csv \
  $B/vla-bench synthetic $W/w70.json --device cuda:0 --runs 1 --warmup 0 > $W/ncu.log 2>&1
echo "== ncu rc $?" >> $S; tail -3 $W/ncu.log >> $S
(cd $W && tar czf $OUT/files.tar.gz t3-* gemm.json gemm.log ncu-w70.csv ncu.log)
tail -c 5000 $S
