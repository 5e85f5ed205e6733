#!/usr/bin/env bash
# Set up the environment (cached venv, see setup_env.sh) and run the quick simulated experiment end to end:
# demos → pi05_small base (lerobot-train) → scripted takeovers → pairs → scorers (lerobot-train) → evaluation →
# outputs/bench/quick/docs/results.md. Extra arguments go to prefflow-bench (e.g. --preset=paper).
set -euo pipefail
cd "$(dirname "$0")/.."
venv="$(bash scripts/setup_env.sh | tail -n 1)"
export HF_HUB_OFFLINE=1 MUJOCO_GL="${MUJOCO_GL:-egl}" LP_NUM_THREADS="${LP_NUM_THREADS:-0}" WANDB_MODE=disabled
exec "$venv/bin/prefflow-bench" --preset=quick "$@"
