#!/bin/bash
# Run 29, call 3 (from the repository root, carrying .device-bin built at the commit that turned
# VLA_ROPE_IN_GEMM and VLA_IMAGE_ON_DEVICE on): the tests those defaults touch, the golden
# policies, table3 twice and table4 with the defaults, then Nsight Compute's duration of every
# launch of one eager action (cost-model tiles, no graphs) of width 70 % and of the 7B: what a
# layer's prefill spends outside its products.
export LD_LIBRARY_PATH=/usr/local/cuda/lib64:${LD_LIBRARY_PATH:-} PATH=/usr/local/cuda/bin:$PATH
export VLA_REQUIRE_GPU=1 VLA_KERNEL_CACHE=/tmp/vla-kernels RUST_BACKTRACE=1
S=$OUT/summary.txt; B=.device-bin; W=$(mktemp -d)
(date -u; nvidia-smi --query-gpu=name,driver_version --format=csv,noheader; cat $B/COMMIT) > $S 2>&1
mkdir -p /tmp/vla-kernels && tar xzf $B/kernels.tar.gz -C /tmp/vla-kernels
timeout 120 $B/cuda_backend --test-threads=1 --exact prefill_attention_on_bf16_rows_matches_f32_bits \
  rgb8_image_gives_the_host_values_bits_and_tokens cuda_policy_matches_cpu_dense cuda_policy_matches_cpu_pruned \
  pdl_decode_chain_matches_plain_and_cpu phased_action_matches_cpu_and_tiles_its_span > $W/tests.log 2>&1
echo "tests rc $?" >> $S; grep -E "^test |test result|panicked" $W/tests.log >> $S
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
OURS='regex:^(add_block|argmax|attn|copy2d|embed|gemm|gemv|layer_norm|normalize_rgb8|patchify|rms_norm|rope|set_rows|splitk_reduce|to_bf16|fill_u32)'
for c in w70 full; do
  VLA_CUDA_GRAPHS=0 VLA_GEMM_AUTOTUNE=0 timeout 80 ncu --clock-control none --cache-control none --csv --page raw \
    --metrics gpu__time_duration.sum --kernel-name "$OURS" --launch-count 1100 --log-file $W/ncu-$c.csv \
    $B/vla-bench synthetic $W/$c.json --device cuda:0 --runs 1 --warmup 0 > $W/ncu-$c.log 2>&1
  echo "== ncu $c rc $?" >> $S; tail -2 $W/ncu-$c.log >> $S
done
(cd $W && tar czf $OUT/files.tar.gz t3-* t4* tests.log ncu-*)
tail -c 6000 $S
