"""`benchmarks/soak.py` at smoke size: it runs end to end on the shipped USB base (20 chunks per mode and batch
size), writes its JSON and its markdown table, and its counters count: a scorer whose ∇F is NaN shows up as
guidance fallbacks, never as non-finite actions. The full soak (10 000 chunks) is run by hand; see
docs/reliability.md."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest
import torch

from ..conftest import make_policy

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def soak():
    spec = importlib.util.spec_from_file_location("soak_benchmark", REPO / "benchmarks" / "soak.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_help(soak, capsys):
    with pytest.raises(SystemExit) as exit_info:
        soak.main(["--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    assert "--chunks" in out and "--policy.path" in out and "--batch-sizes" in out and "--json" in out


def test_soak_at_smoke_size_on_the_shipped_base(soak, tmp_path, capsys):
    out = tmp_path / "soak.json"
    argv = ["--chunks", "20", "--window", "10", "--train-steps", "2", "--threads", "1", "--json", str(out)]
    assert soak.main(argv) == 0
    record = json.loads(out.read_text())
    assert record["base_fingerprint"].startswith("sha256:") and record["window_chunks"] == 10
    assert len(record["train_losses"]) == 2  # the scorer was trained here (first and last loss)
    runs = {(r["mode"], r["batch_size"]): r for r in record["results"]}
    assert set(runs) == {("guided", 1), ("base", 1), ("guided", 10), ("base", 10)}
    for (mode, batch_size), r in runs.items():
        assert r["chunks"] == 20 and r["calls"] == 20 // batch_size
        assert len(r["windows"]) == 2 and [w["chunks_done"] for w in r["windows"]] == [10, 20]
        assert sum(w["calls"] for w in r["windows"]) == r["calls"]
        assert 0 < r["p50_ms"] <= r["p99_ms"] and r["rss_end_mib"] > 100
        assert r["non_finite_chunks"] == 0 and r["guidance_fallback_steps"] == 0 and r["capped_steps"] == 0
    table = capsys.readouterr().out
    assert table.count("\n| guided |") == 2 and table.count("\n| base |") == 2 and "| p50 ms | p99 ms |" in table


def test_a_nan_scorer_counts_as_fallbacks_not_as_bad_actions(soak, base_dir, processors):
    policy = make_policy(base_dir)
    with torch.no_grad():
        for p in policy.scorer.parameters():
            p.fill_(float("nan"))
    pre, _ = processors
    from ..conftest import raw_batch

    raw = raw_batch(2)
    batches = [pre({k: v for k, v in raw.items() if not k.startswith("observation.prefflow.")})]
    r = soak.soak(policy, batches, "guided", 2, 6, 4, torch.device("cpu"))
    steps = policy.backbone.num_inference_steps
    assert r["calls"] == 3 and r["non_finite_chunks"] == 0
    assert r["guidance_fallback_steps"] == 3 * 2 * steps  # every (sample, flow step) of every call
    assert r["non_finite_steps_counted_by_policy"] == r["guidance_fallback_steps"]
