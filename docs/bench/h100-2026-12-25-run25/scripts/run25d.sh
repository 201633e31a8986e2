#!/bin/bash
# Call 4 (3f0e3fb, carry .device-bin .device-exp): the experiment again, then the wide chain against
# the 8-warp one (golden policies under each variant).
./.device-exp/narrow_chain 20 > $OUT/narrow4.txt 2>&1
SUITE=0 VARIANTS="- VLA_CHAIN_WIDE=1 VLA_CHAIN_WIDE=1,VLA_CHAIN_QKV=1 -" \
  VARIANT_TESTS="cuda_policy_matches_cpu_dense cuda_policy_matches_cpu_pruned" LIMIT=420 bash .device-bin/variants.sh
