#!/bin/bash
# Call 5 (fc5991f: the release/acquire barrier, the wide chain on): the whole GPU suite, then the
# fused forms against the defaults and the 8-warp chain.
VARIANTS="- VLA_CHAIN_QKV=1 VLA_CHAIN_ATTN=1 VLA_CHAIN_ATTN=1,VLA_CHAIN_QKV=1 VLA_CHAIN_WIDE=0 -" \
  VARIANT_TESTS="cuda_policy_matches_cpu_dense cuda_policy_matches_cpu_pruned" LIMIT=560 bash .device-bin/variants.sh
