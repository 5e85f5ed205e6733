"""The benchmark's subprocess runner: LeRobot's and prefflow's console scripts, each with its output in a log file
(split out of `pipeline.py`, which re-exports `BIN`, `SCORER_THREADS` and `lerobot_train`)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

BIN = Path(sys.executable).parent  # the console scripts of this interpreter's environment

# The scorer (and the QGF critic) train on one thread. Two one-thread trainings side by side finish in 38.0 s
# against 58.3 s for two two-thread ones in turn (300 steps, benchmarks/parallel_scorers.py), and with a second
# thread a step took 20x longer whenever another job held a core (OpenMP threads waiting on each other: the update
# took 1.36 s against 0.07 s).
SCORER_THREADS = 1


def script_env() -> dict:
    """The environment every console script runs in: offline, no wandb, headless MuJoCo."""
    return dict(os.environ, HF_HUB_OFFLINE=os.environ.get("HF_HUB_OFFLINE", "1"), WANDB_MODE="disabled",
                MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), LP_NUM_THREADS=os.environ.get("LP_NUM_THREADS", "0"))


def run_script(cmd: list[str], log_file: Path, extra_env: dict | None = None) -> None:
    """Run a console script, its output in `log_file`; on failure show the end of the log."""
    log_file.parent.mkdir(parents=True, exist_ok=True)
    with open(log_file, "w") as log:
        proc = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, env={**script_env(), **(extra_env or {})},
                              cwd=log_file.parent)
    if proc.returncode != 0:
        tail = log_file.read_text()[-4000:]
        raise RuntimeError(f"`{' '.join(cmd[:3])} …` failed (exit {proc.returncode}); see {log_file}:\n{tail}")


def lerobot_train(out: Path, dataset_root: Path, steps: int, batch: int, policy_args: list[str], seed: int,
                  log_name: str, threads: int | None = None, save_every: int | None = None) -> Path:
    """lerobot-train into `out/train`; returns the final `pretrained_model` folder. `threads`: torch's CPU threads;
    `save_every`: also keep the checkpoints of every multiple of it (`train/checkpoints/<step:06d>`)."""
    cmd = [str(BIN / "lerobot-train"), *policy_args, f"--dataset.repo_id=local/{dataset_root.name}",
           f"--dataset.root={dataset_root}", f"--output_dir={out / 'train'}", f"--steps={steps}",
           f"--save_freq={save_every or steps}", f"--batch_size={batch}", f"--seed={seed}", "--policy.device=cpu",
           "--policy.push_to_hub=false", "--trackio.enable=false", "--num_workers=0", f"--log_freq={max(1, steps // 20)}"]
    run_script(cmd, out / f"{log_name}.log",
               {"OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)} if threads else None)
    return out / "train" / "checkpoints" / "last" / "pretrained_model"
