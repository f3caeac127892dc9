#!/usr/bin/env bash
# Issue 16's GPU training, sized for one lent device session (15 minutes of device time in all,
# one command of at most 10 minutes): train a config for at most TRAIN_SECONDS, then bring back
# the final weights, or the latest checkpoint's where time ran out, with the training log and
# metrics; compare them here with pipelines/compare_weights.py and the Strecha benchmark
# (docs/experiments.md, "How weights are chosen").
#
# Set up pycolmap for the device as pipelines/device_session.sh says, then, with the device
# tool: command "bash pipelines/device_train.sh", carry [".device"], timeout_s 580.
#   TRAIN_CONFIG   default configs/train/small_real_scale_gpu.yaml (small weights: 31 MB come
#                  back; the paper preset's 264 MB would not, so compare those on the device)
#   TRAIN_SECONDS  default 480
# Extra arguments go to pipelines/train_small.py (e.g. --set steps=2000).
set -euo pipefail
out=${OUT:-outputs/device_train}
config=${TRAIN_CONFIG:-configs/train/small_real_scale_gpu.yaml}
budget=${TRAIN_SECONDS:-480}
run=${TRAIN_RUN:-/tmp/device_train}
mkdir -p "$out" /tmp/site
if [ -f .device/pycolmap.tar.xz ]; then tar -C /tmp/site -xJf .device/pycolmap.tar.xz; fi
export PYTHONPATH="$PWD:/tmp/site" PYTHONUNBUFFERED=1
status=0
timeout "$budget" python pipelines/train_small.py "$run" "$config" \
    --set "init_weights=$PWD/scnet_sfm/model/weights/scnet-small.safetensors" "$@" \
    >"$out/train.log" 2>&1 || status=$?
stage=$(find "$run" -mindepth 1 -maxdepth 1 -type d -name '1-*' | head -n 1)
if [ -z "$stage" ]; then
    echo "training made no run folder (exit $status); see $out/train.log" >&2
    exit 1
fi
cp "$stage/config.yaml" "$stage/metrics.jsonl" "$out/" 2>/dev/null || true
if [ -f "$stage/weights.safetensors" ]; then
    cp "$stage/weights.safetensors" "$out/weights.safetensors"
else
    latest=$(find "$stage/checkpoints" -name 'step_*.safetensors' 2>/dev/null | sort | tail -n 1)
    if [ -z "$latest" ]; then
        echo "no checkpoint within $budget s (exit $status); see $out/train.log" >&2
        exit 1
    fi
    cp "$latest" "$out/$(basename "$latest")"
fi
echo "training exit $status (124: stopped at $budget s); brought back: $(ls "$out")"
