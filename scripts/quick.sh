#!/usr/bin/env bash
# Set up the environment (cached venv, see setup_env.sh) and run the quick simulated experiment (~10 min on 2 CPU
# cores): the shipped, trained pi05_small USB base (lerobot_prefflow/shipped_bases/usb, fingerprint-checked) →
# anchor demos → scripted takeovers → pairs → scorer (lerobot-train) → λ on validation seeds → the frozen base and
# PreferenceFlow on 50 evaluation trials each → outputs/bench/quick/docs/results.md. Extra arguments go to
# prefflow-bench (e.g. --preset=paper, or --set eval_episodes=100).
set -euo pipefail
cd "$(dirname "$0")/.."
venv="$(bash scripts/setup_env.sh | tail -n 1)"
export HF_HUB_OFFLINE=1 MUJOCO_GL="${MUJOCO_GL:-egl}" LP_NUM_THREADS="${LP_NUM_THREADS:-0}" WANDB_MODE=disabled
exec "$venv/bin/prefflow-bench" --preset=quick "$@"
