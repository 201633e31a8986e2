#!/bin/bash
# Calls 1-3 and 9 (and the first step of call 4): the narrow-layer experiment, built on the development
# machine with `nvcc -O3 -arch=sm_90a -o .device-exp/narrow_chain kernels/experiments/narrow_chain.cu`
# (PyPI's nvidia-cuda-nvcc 13.0, with nvidia-nvvm and nvidia-cuda-crt pinned to 13.0 too), carried as
# .device-exp. 20 repetitions of 29 layers per variant, two passes.
./.device-exp/narrow_chain 20 2>&1 | tee $OUT/narrow.txt
