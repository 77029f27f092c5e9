#!/usr/bin/env bash
# The prepared GPU check, for the first machine with a GPU: at most 8 minutes, one table.
#
#   bash bench/gpu_check.sh                 # cuda:0: pytest -k cuda, CUDA-vs-CPU equality, headline benchmarks
#   bash bench/gpu_check.sh --json out.json # also the rows as JSON
#   DEVICE=cuda:1 bash bench/gpu_check.sh
#   bash bench/gpu_check.sh --device cpu --quick   # the CPU path (what tests/commands/test_gpu_check.py runs)
#
# bench/gpu_check.py keeps its own budget (--budget, default 460 s: checks that would start past it are
# failed rows); the outer timeout only guards against a hang.  Expected table: docs/cuda.md.
set -uo pipefail
cd "$(dirname "$0")/.."
export PYTHONUNBUFFERED=1
exec timeout --kill-after=10 480 python bench/gpu_check.py --device "${DEVICE:-cuda:0}" "$@"
