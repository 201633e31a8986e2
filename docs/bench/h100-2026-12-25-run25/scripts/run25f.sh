#!/bin/bash
# Call 6 (0c5d4ab: the q|k|v in the wide chain by default, its attention phase in 8-warp groups),
# which came on an H200: the whole GPU suite, then the attention in the chain (wide and 8-warp).
VARIANTS="- VLA_CHAIN_ATTN=1 VLA_CHAIN_ATTN=1,VLA_CHAIN_WIDE=0 -" \
  VARIANT_TESTS="cuda_policy_matches_cpu_dense cuda_policy_matches_cpu_pruned" LIMIT=480 bash .device-bin/variants.sh
