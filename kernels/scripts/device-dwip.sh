#!/bin/bash
# One device call: `vla-prune dwip` (DLP 30 % + WP 32 % to 4.3 B, 30 calibration samples) on
# OpenVLA-7B-shaped synthetic weights written to the device's disk, with the peak GPU memory (sampled
# by nvidia-smi every 200 ms) and the peak host memory (/usr/bin/time), then one action from the
# pruned checkpoint on the GPU. Expects .device-bin/{vla,vla-tools,vla-prune} (release, --features
# cuda). Results in $OUT: summary.txt, dwip.json, dwip.log, gpu-mem.csv.
# A device call runs at most 10 minutes: `dwip.sh prepare` (weights and calibration set, ~4 min)
# and `dwip.sh run` (the pruning and the action) can go in two back-to-back calls; no argument runs both.
PHASE=${1:-all}
export LD_LIBRARY_PATH=/usr/local/cuda/lib64:${LD_LIBRARY_PATH:-}
export VLA_KERNEL_CACHE=/tmp/vla-kernels RUST_BACKTRACE=1
# Kernels compiled on the development machine (build-device-bin.sh), if it could: no NVRTC here.
[ -f .device-bin/kernels.tar.gz ] && mkdir -p /tmp/vla-kernels && tar xzf .device-bin/kernels.tar.gz -C /tmp/vla-kernels
B=.device-bin; S=$OUT/summary.txt; W=${VLA_DWIP_WORK:-/tmp/dwip}
mkdir -p $W
(date -u; nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader) | tee $S
# `run` on a fresh machine (the previous one went back, and its disk with it) prepares first.
[ "$PHASE" = run ] && [ ! -f $W/calib.json ] && { echo "no prepared data on this machine: preparing first" >> $S; PHASE=all; }
if [ "$PHASE" != run ]; then
echo "== synthetic 7B weights" >> $S
/usr/bin/time -f "make-synthetic %e s, peak RSS %M kB" $B/vla-tools make-synthetic --config configs/openvla-7b.json --out $W/synth7b 2>> $S >/dev/null; echo "rc $?" >> $S
echo "== calibration set (30 + 8 held out)" >> $S
$B/vla-tools make-manifest --out $W/frames --n 40 >> $S 2>&1
$B/vla-prune calib --manifest $W/frames/manifest.jsonl --out $W/calib.json --n 30 --heldout 8 >> $S 2>&1; echo "rc $?" >> $S
fi
[ "$PHASE" = prepare ] && { cat $S; exit 0; }
echo "== dwip (table4-dlp30-wp32)" >> $S
# --fallback-best: random weights have no redundant layers, so no merge keeps the cosine above the
# recipe's τ = 0.9 (the first run stopped after 5 of 10 merges); each pass then merges its best pair.
nvidia-smi --query-gpu=timestamp,memory.used --format=csv,noheader,nounits -lms 200 > $OUT/gpu-mem.csv &
SMI=$!
# Per process too: other work may share the GPU (the device call runs the GPU tests beside it).
nvidia-smi --query-compute-apps=pid,process_name,used_memory --format=csv,noheader,nounits -lms 200 > $OUT/gpu-proc-mem.csv &
SMI2=$!
/usr/bin/time -f "dwip %e s wall, peak RSS %M kB" timeout ${T_DWIP:-900} $B/vla-prune dwip --recipe configs/recipes/table4-dlp30-wp32.toml \
  --model $W/synth7b --calib $W/calib.json --out $W/pruned --device cuda --fallback-best --json > $OUT/dwip.json 2> $OUT/dwip.log
echo "dwip rc $?" >> $S
kill $SMI $SMI2
tail -2 $OUT/dwip.log >> $S
awk -F', ' 'NR == 1 || $2 > m { m = $2 } END { print "peak GPU memory used " m " MiB (whole device, sampled every 200 ms)" }' $OUT/gpu-mem.csv >> $S
awk -F', ' '$2 ~ /vla-prune/ && $3 + 0 > m { m = $3 + 0 } END { print "peak GPU memory of vla-prune " m " MiB (its own allocations, sampled every 200 ms)" }' $OUT/gpu-proc-mem.csv >> $S
python3 -c "import json,sys; d=json.load(open('$OUT/dwip.json')); print('planned', d.get('planned_parameters'), 'written', d.get('total_parameters'), 'seconds', d.get('seconds'))" >> $S 2>&1
echo "== pruned checkpoint on the GPU" >> $S
timeout 120 $B/vla run --model $W/pruned --image tests/golden/images/scene_224.png --instruction "open the top drawer" --device cuda --json >> $S 2>&1; echo "rc $?" >> $S
cat $S
# A device call brings back at most 8 files: past that, all but the summaries go into one archive.
if [ "$(find "$OUT" -type f | wc -l)" -gt 8 ]; then
  (cd "$OUT" && find . -type f ! -name 'summary*' ! -name files.tar.gz | tar czf files.tar.gz -T - --remove-files)
fi
