#!/usr/bin/env bash
# Full-model training throughput on a GPU with mixed precision at batch 16, and the data
# loader's rate at the same input size (what BENCHMARKS.md asks a GPU machine to record).
# Usage: benchmarks/gpu_train.sh [DATASET]   (default: a synthetic dataset made on the fly)
set -euo pipefail
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader || true
fusion bench model --model full --imgsz 512 --device cuda --repeats 20
fusion bench train "$@" --models full --imgsz 512 --batch 16 --steps 20 --device cuda --amp --workers 4,8 --threads 8
