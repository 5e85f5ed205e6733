"""README §1's simulation walk-through runs as written (issue 33).

The commands live once, in README.md between the `sim-walkthrough` markers; docs/recording_sim.md repeats the block
verbatim (checked here), and the slow test runs it in bash from the repository's root at small sizes, set only
through the block's own variables (RUNS, DEMOS, EPISODES, STEPS), with the shipped base.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
BEGIN, END = "<!-- sim-walkthrough:begin -->", "<!-- sim-walkthrough:end -->"
SUMMARY = re.compile(r"prefflow_sim\[[^\]]*\]: (\d+) episodes, (\d+) successes, (\d+) takeovers, (\d+) takeover frames")


def walkthrough(path: Path) -> str:
    text = path.read_text()
    assert text.count(BEGIN) == 1 and text.count(END) == 1, f"{path}: one {BEGIN} ... {END} block"
    block = text[text.index(BEGIN) + len(BEGIN):text.index(END)].strip()
    assert block.startswith("```bash\n") and block.endswith("\n```"), block[:40]
    return block[len("```bash\n"):-len("\n```")]


def test_the_docs_page_repeats_the_readmes_commands_verbatim():
    assert walkthrough(REPO / "docs" / "recording_sim.md") == walkthrough(REPO / "README.md")


def test_the_walkthrough_uses_the_shipped_base_and_the_flags_the_scripted_human_needs():
    commands = walkthrough(REPO / "README.md")
    assert "BASE=${BASE:-lerobot_prefflow/shipped_bases/usb}" in commands
    assert (REPO / "lerobot_prefflow" / "shipped_bases" / "usb" / "model.safetensors").is_file()
    assert "--strategy.smooth_handover=false" in commands  # the scripted teleoperator needs no slide
    assert "--scored_offset" not in commands  # sync deployment: the default window, from conversion to deployment


@pytest.mark.slow
def test_the_walkthrough_runs_as_written_at_small_sizes(tmp_path):
    runs = tmp_path / "runs"
    bin_dir = Path(sys.executable).parent
    env = {**os.environ, "RUNS": str(runs), "DEMOS": "2", "EPISODES": "2", "STEPS": "2",
           "PATH": f"{bin_dir}{os.pathsep}{os.environ.get('PATH', '')}", "HF_LEROBOT_HOME": str(tmp_path / "home"),
           "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")])),
           "OMP_NUM_THREADS": "1", "WANDB_MODE": "disabled"}
    env.pop("BASE", None)
    script = "set -euo pipefail\n" + walkthrough(REPO / "README.md")
    proc = subprocess.run(["bash", "-c", script], cwd=REPO, env=env, capture_output=True, text=True, timeout=1500)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out[-6000:]
    assert (runs / "demos_usb" / "meta" / "info.json").is_file()
    assert json.loads((runs / "demos_usb" / "meta" / "info.json").read_text())["total_episodes"] == 2
    assert (runs / "pairs_usb" / "meta" / "prefflow_pairs.json").is_file()
    scorer = runs / "scorer_usb" / "checkpoints" / "last" / "pretrained_model"
    config = json.loads((scorer / "config.json").read_text())
    assert config["type"] == "prefflow" and config["base_path"] == "lerobot_prefflow/shipped_bases/usb"
    # one summary line per command on the sim robot: demos, takeovers, and the two deployments
    summaries = [tuple(map(int, m)) for m in SUMMARY.findall(out)]
    assert len(summaries) == 4, out[-4000:]
    assert summaries[0][0] >= 2 and summaries[1][0] >= 2 and [s[0] for s in summaries[2:]] == [2, 2]
    assert summaries[2][2] == summaries[3][2] == 0  # nobody takes over during a deployment
    frozen, guided = ([json.loads(line) for line in (runs / f"deploy_{name}.jsonl").read_text().splitlines()]
                      for name in ("frozen", "guided"))
    assert [r["seed"] for r in frozen] == [r["seed"] for r in guided] and len(frozen) == 2  # paired
    assert [s[1] for s in summaries[2:]] == [sum(r["success"] for r in rs) for rs in (frozen, guided)]
    assert "Svt[info]" not in out and "The size of tensor" not in out
