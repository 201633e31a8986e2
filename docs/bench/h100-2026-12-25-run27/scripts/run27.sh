#!/bin/bash
# Run 27's final call (call 8): run 26's final script, unchanged (the whole GPU suite, table3 three
# times, table4, the 7B and pruned-layer decode timings).
exec bash docs/bench/h100-2026-12-25-run26/scripts/run26.sh "$@"
