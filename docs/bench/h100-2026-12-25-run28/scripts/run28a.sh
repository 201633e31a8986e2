#!/bin/bash
# Run 28, call A (from the repository root, carrying .device-bin and .device-exp/decode_layer.gz):
# the decode-layer experiment's prefetch variants, table3 with the 8-bit image on the device
# (`--input rgb8`), then the GPU suite and the variants side by side (the chain's prefetch at its
# start, the RoPE in the q|k|v launch's store), the pruned golden policy under each.
export LD_LIBRARY_PATH=/usr/local/cuda/lib64:${LD_LIBRARY_PATH:-}
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader > $OUT/device.txt
if [ -f .device-exp/decode_layer.gz ]; then
  gunzip -c .device-exp/decode_layer.gz > /tmp/decode_layer && chmod +x /tmp/decode_layer
  timeout 30 /tmp/decode_layer 20 > $OUT/decode_layer.txt 2>&1
fi
mkdir -p /tmp/vla-kernels && tar xzf .device-bin/kernels.tar.gz -C /tmp/vla-kernels
VLA_REQUIRE_GPU=1 VLA_KERNEL_CACHE=/tmp/vla-kernels timeout 90 .device-bin/vla-bench table3 --device cuda:0 \
  --input rgb8 --json $OUT/t3-rgb8.json --markdown $OUT/t3-rgb8.md > $OUT/t3-rgb8.log 2>&1
SUITE=1 LIMIT=${LIMIT:-330} VARIANT_TESTS="${VARIANT_TESTS:-cuda_policy_matches_cpu_pruned}" \
  VARIANTS="${VARIANTS:-- VLA_CHAIN_PREFETCH_MLP=2048 VLA_ROPE_IN_GEMM=1 VLA_CHAIN_PREFETCH_MLP=2048,VLA_ROPE_IN_GEMM=1}" \
  bash .device-bin/variants.sh
