#!/bin/bash
# Run 29, call 5 (from the repository root, carrying .device-bin built at the commit that widened
# RMSNorm's and argmax's batches of loads to 16): the same commands as call 4 (the whole GPU suite,
# table3 twice and table4 with the defaults, then Nsight Compute's durations of the norms, the
# gather and argmax in one eager width-70 % action).
exec bash "$(dirname "$0")/call4.sh"
