#!/bin/bash
# Builds, on the development machine, everything the device scripts run, into .device-bin/ (ignored by
# git; name it in the device tool's `carry`): the GPU test binary, vla, vla-bench, vla-tools and
# vla-prune (release, --features cuda, debug info stripped), and the device scripts themselves.
set -euo pipefail
cd "$(dirname "$0")/../.."
cargo build --release --locked --features cuda -p vla-tools --bin vla --bin vla-bench --bin vla-tools --bin vla-prune
test_bin=$(cargo test --release --locked --features cuda --no-run --test cuda_backend --message-format=json 2>/dev/null |
    python3 -c 'import json,sys
for l in sys.stdin:
    m = json.loads(l)
    if m.get("reason") == "compiler-artifact" and m.get("target", {}).get("name") == "cuda_backend" and m.get("executable"):
        print(m["executable"])')
mkdir -p .device-bin
objcopy --strip-debug "$test_bin" .device-bin/cuda_backend
objcopy --strip-debug target/release/vla-bench .device-bin/vla-bench
# The tools the device scripts use least lose their symbols too (a backtrace there shows addresses
# only): the device tool carries 64 MiB with the tree, and .device-bin/ with symbols everywhere
# (54 MB) no longer fit beside it (run 21).
for b in vla vla-tools vla-prune; do
    strip --strip-all -o ".device-bin/$b" "target/release/$b"
done
cp kernels/scripts/device-all.sh .device-bin/all.sh
cp kernels/scripts/device-dwip.sh .device-bin/dwip.sh
cp kernels/scripts/device-run.sh .device-bin/run.sh
cp kernels/scripts/device-session.sh .device-bin/session.sh
cp kernels/scripts/device-profile.sh .device-bin/profile.sh
cp kernels/scripts/device-variants.sh .device-bin/variants.sh
cp kernels/scripts/device-short.sh .device-bin/short.sh
cp kernels/scripts/device-gemm.sh .device-bin/gemm.sh
cp kernels/scripts/device-ncu.sh .device-bin/ncu.sh
cp kernels/scripts/device-ab.sh .device-bin/ab.sh
# The kernel cache for sm_90 (H100/H200), compiled here with PyPI's libnvrtc 13.0 when it is found
# (VLA_NVRTC_LIB or the CI venv): the device scripts unpack it into their VLA_KERNEL_CACHE, so a cold
# machine spends no device time in NVRTC (about 75 s in run 13).
# Packed (gzip: about 5 MB against 29), as the device tool carries 64 MiB at most.
rm -f .device-bin/kernels.tar.gz
venv_lib=$(ls -d "${VLA_CI_VENV:-$HOME/.cache/vla-edge/ci-venv}"/lib/python3*/site-packages/nvidia/cu13/lib 2>/dev/null | head -1)
if [ -n "${VLA_NVRTC_LIB:-$venv_lib}" ]; then
    kc=$(mktemp -d)
    VLA_NVRTC_LIB=${VLA_NVRTC_LIB:-$venv_lib} .device-bin/vla-tools make-kernel-cache --arch sm_90 --out "$kc"
    tar czf .device-bin/kernels.tar.gz -C "$kc" --exclude '*.tmp' .
    rm -rf "$kc"
else
    echo "no libnvrtc here: the device compiles its kernels on first use"
fi
# LEAN=1 leaves out the tools that only session.sh and dwip.sh run (vla, vla-tools, vla-prune:
# 12 MiB), so an experiment's binary fits the carry beside .device-bin (run 28's scripts need only
# cuda_backend and vla-bench).
if [ "${LEAN:-0}" = 1 ]; then
    rm -f .device-bin/vla .device-bin/vla-tools .device-bin/vla-prune
fi
du -sh .device-bin/*
tree=$(git ls-files -z | xargs -0 du -cb | tail -1 | cut -f1)
bin=$(du -sb .device-bin | cut -f1)
echo "carry: .device-bin $((bin >> 20)) MiB + tree $((tree >> 20)) MiB (the device tool takes 64 MiB)"
