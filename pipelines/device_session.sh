#!/usr/bin/env bash
# The GPU checks that issues 15 and 16 ask for, sized for one lent device session (15 minutes
# of device time in all, one command of at most 10 minutes).
#
# The device machine has PyTorch, h5py, OpenCV, SciPy and the rest, but no pycolmap and no
# network, and at most 64 MiB travel with the working tree (the shipped weights are 31 MB of
# it). So pycolmap goes along as an xz archive of its wheel (22 MB). Prepare it on the build
# machine, once per checkout:
#
#   echo /.device/ >> .git/info/exclude && mkdir -p .device
#   python3 -m pip download --no-deps --only-binary=:all: --python-version 3.12 \
#       --implementation cp --platform manylinux_2_28_x86_64 -d /tmp/wheels pycolmap==4.2.1
#   rm -rf /tmp/pycolmap-wheel && mkdir /tmp/pycolmap-wheel && \
#       (cd /tmp/pycolmap-wheel && unzip -q /tmp/wheels/pycolmap-4.2.1-*.whl && \
#        tar -cJf "$OLDPWD/.device/pycolmap.tar.xz" .)
#
# Then, with the device tool: command "bash pipelines/device_session.sh", carry [".device"],
# timeout_s 540. Everything it measures lands in $OUT (bench_model_cuda.md: the network's
# forward time and memory on the GPU, fp32 and bf16; bench_verify_cuda.md: verify against
# COLMAP with --device cuda, the network of batch k + 1 overlapping the estimation of batch k).
set -euo pipefail
out=${OUT:-outputs/device}
mkdir -p "$out" /tmp/site
tar -C /tmp/site -xJf .device/pycolmap.tar.xz
export PYTHONPATH="$PWD:/tmp/site" PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv >"$out/gpu.txt"
nproc >>"$out/gpu.txt"
python -c "import pycolmap, torch; print(pycolmap.__version__, torch.__version__)" >>"$out/gpu.txt"
timeout 200 python pipelines/bench_model.py --device cuda --output "$out/bench_model_cuda.md" \
    2>&1 | tee "$out/bench_model.log" | tail -20
timeout 300 python pipelines/bench_verify.py --device cuda --pairs 1000 --memory-pairs 1000 \
    --out /tmp/bench_verify 2>&1 | tee "$out/bench_verify.log" | tail -20
grep '^|\|^[A-Z]' "$out/bench_verify.log" >"$out/bench_verify_cuda.md" || true
