#!/usr/bin/env bash
# Set up the environment (cached venv, see setup_env.sh) and run the test suite offline on the CPU.
set -euo pipefail
cd "$(dirname "$0")/.."
venv="$(bash scripts/setup_env.sh | tail -n 1)"
export HF_HUB_OFFLINE=1 MUJOCO_GL="${MUJOCO_GL:-egl}" LP_NUM_THREADS="${LP_NUM_THREADS:-0}" WANDB_MODE=disabled
exec "$venv/bin/python" -m pytest -q -p no:cacheprovider "$@" tests
