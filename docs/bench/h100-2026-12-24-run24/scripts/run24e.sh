#!/bin/bash
# Run 24, call 5: call 4's script (run24d.sh) again, at the build whose branch rule also took a
# fork_join branch's products onto the swapped tiles only; odd tables with the rule
# (VLA_BRANCH_SHARE=1, that build's default), even ones without (=0).
exec bash "$(dirname "$0")/run24d.sh"
