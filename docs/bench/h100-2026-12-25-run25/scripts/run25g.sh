#!/bin/bash
# Run 25, call 7: the final build (the wide chain, the q|k|v in it, the release/acquire barrier):
# the whole GPU suite, table3 three times with the tuner's tower choices logged, table4: run 24's
# call-6 script, unchanged.
bash docs/bench/h100-2026-12-24-run24/scripts/run24f.sh
