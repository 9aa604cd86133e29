#!/usr/bin/env bash
# The prepared GPU check (issue 16): one command, a few minutes, on a machine with CUDA torch (no ROS needed).
#   bench/gpu.sh > gpu.jsonl
# PAPER per frame (encode, refine, query at 1 s, six-horizon splat) in eager and TorchScript, float32 and what
# 'auto' picks; then the CUDA splat at Q = 6,400 / 12,800 / 25,600 (forward, forward+backward, sparse inference).
# Every JSON line names the CPU, its ISA and the GPU. Targets on one H100: PAPER per frame <= 40 ms, query <= 2 ms.
set -euo pipefail
cd "$(dirname "$0")/.."
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
python - <<'PY'
import torch
assert torch.cuda.is_available(), "bench/gpu.sh needs a CUDA device (torch.cuda.is_available() is False)"
print(f"# {torch.cuda.get_device_name(0)}, torch {torch.__version__}", flush=True)
PY
python bench/model.py --preset PAPER --device cuda --repeats 20 --json
python bench/model.py --preset SMALL --device cuda --repeats 20 --json
python bench/splat.py --device cuda --repeats 10 --six-slices --json
