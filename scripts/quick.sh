#!/usr/bin/env bash
# Set up the environment (cached venv, see setup_env.sh) and run the quick simulated experiment (~11 min on 2 CPU
# cores): the shipped, trained pi05_small USB base (lerobot_prefflow/shipped_bases/usb, fingerprint-checked) →
# anchor demos → scripted takeovers on the multi-cell gap (deploy_cells) → pairs → scorer (lerobot-train) → λ and
# the constant's scale on validation seeds → the frozen base, the constant correction, the shuffled context and
# PreferenceFlow on 50 evaluation trials each → outputs/bench/quick/docs/results.md. Extra arguments go to
# prefflow-bench (e.g. --preset=paper, or --set eval_episodes=100).
set -euo pipefail
cd "$(dirname "$0")/.."
venv="$(bash scripts/setup_env.sh | tail -n 1)"
export HF_HUB_OFFLINE=1 MUJOCO_GL="${MUJOCO_GL:-egl}" LP_NUM_THREADS="${LP_NUM_THREADS:-0}" WANDB_MODE=disabled
# One torch thread, as docs/quick was measured: beside other jobs on 2 cores, two threads made the takeover episodes
# about 5x slower (24 episodes in about 6 min, against 50 in 2 min 28 s at one thread; the other jobs differed).
# `--jobs` workers (several tasks, e.g. --preset=paper) set their own share of the cores.
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}" MKL_NUM_THREADS="${MKL_NUM_THREADS:-1}"
exec "$venv/bin/prefflow-bench" --preset=quick "$@"
