#!/bin/bash
# Run 28, call B (from the repository root, carrying .device-bin and .device-exp/decode_layer.gz),
# short for the device time left: the decode-layer experiment; the new GPU tests and the golden
# policies under the session's three knobs; table3 with the defaults, with the three knobs, with
# the 8-bit image (`--input rgb8`), and with the defaults again.
export LD_LIBRARY_PATH=/usr/local/cuda/lib64:${LD_LIBRARY_PATH:-}
export VLA_REQUIRE_GPU=1 VLA_KERNEL_CACHE=/tmp/vla-kernels RUST_BACKTRACE=1
S=$OUT/summary.txt; B=.device-bin
(date -u; nvidia-smi --query-gpu=name,driver_version --format=csv,noheader) > $S
if [ -f .device-exp/decode_layer.gz ]; then
  gunzip -c .device-exp/decode_layer.gz > /tmp/decode_layer && chmod +x /tmp/decode_layer
  timeout 30 /tmp/decode_layer 20 > $OUT/decode_layer.txt 2>&1
  grep -v step $OUT/decode_layer.txt | head -18 >> $S
fi
mkdir -p /tmp/vla-kernels && tar xzf $B/kernels.tar.gz -C /tmp/vla-kernels
timeout 60 $B/cuda_backend --test-threads=1 --nocapture --exact norms_match_cpu > $OUT/tests.log 2>&1
timeout 60 $B/cuda_backend --test-threads=1 --nocapture --exact pdl_decode_chain_matches_plain_and_cpu >> $OUT/tests.log 2>&1
echo "chain test rc $?" >> $S
timeout 90 $B/cuda_backend --test-threads=1 --exact prefill_attention_on_bf16_rows_matches_f32_bits \
  rgb8_image_gives_the_host_values_bits_and_tokens phased_action_matches_cpu_and_tiles_its_span >> $OUT/tests.log 2>&1
echo "new tests rc $?" >> $S
VLA_ROPE_IN_GEMM=1 VLA_CHAIN_PREFETCH_MLP=2048 VLA_IMAGE_ON_DEVICE=1 timeout 60 $B/cuda_backend --test-threads=1 \
  --exact cuda_policy_matches_cpu_dense cuda_policy_matches_cpu_pruned >> $OUT/tests.log 2>&1
echo "golden policies, the three knobs, rc $?" >> $S
grep -E "^test |test result|panicked" $OUT/tests.log >> $S
t3() {  # name, env assignments (one word, comma-separated, or -), vla-bench flags
  local n=$1 e=$2; shift 2
  local knobs=(); [ "$e" = - ] || IFS=, read -r -a knobs <<< "$e"
  env "${knobs[@]}" timeout 60 $B/vla-bench table3 --device cuda:0 --json $OUT/t3-$n.json --markdown $OUT/t3-$n.md "$@" > $OUT/t3-$n.log 2>&1
  echo "== table3 $n: $e $* (rc $?)" >> $S
  sed -n '/^| row | params (B) | LLM/,/^$/p' $OUT/t3-$n.md | cut -d'|' -f2,6,13 >> $S
  sed -n '/^| row | params (B) | width/,/^$/p' $OUT/t3-$n.md | cut -d'|' -f2,6 >> $S
}
t3 1 -
t3 2 VLA_CHAIN_PREFETCH_MLP=2048,VLA_ROPE_IN_GEMM=1,VLA_IMAGE_ON_DEVICE=1
t3 3 - --input rgb8
t3 4 -
tail -c 5000 $S
