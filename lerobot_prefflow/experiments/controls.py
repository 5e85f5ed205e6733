"""Table IV's controls in the benchmark: constant correction and shuffled context (lerobot_prefflow/controls.py).

Both deploy the full scorer's checkpoint with config overrides, so they run exactly as every other method does:
- constant correction: `inference_mode=base` (the scorer is never called) plus the mean (human − robot) pair
  difference on every action, its scale the best of `Preset.constant_scales` on validation seeds;
- shuffled context: PreferenceFlow at its chosen λ, guiding each episode with another episode's features.
"""

from __future__ import annotations

from collections.abc import Callable


def constant_offset(scorer_model, pairs) -> list[float]:
    """The mean (human − robot) pair difference of `pairs`' dataset, in the base's normalised action units."""
    from lerobot.configs.policies import PreTrainedConfig

    from lerobot_prefflow.controls import mean_pair_difference, normalised_offset
    from lerobot_prefflow.policies.prefflow.processor_prefflow import make_prefflow_pre_post_processors

    cfg = PreTrainedConfig.from_pretrained(str(scorer_model.path / "model"))
    preprocessor, _ = make_prefflow_pre_post_processors(cfg)
    raw = mean_pair_difference(pairs.path / "dataset", cfg.scored_steps)
    return [round(v, 6) for v in normalised_offset(preprocessor, raw)]  # rounded: a stable stage key


def run_controls(bench, task: str, scorer, pairs, lam: float, report: Callable, out: dict) -> None:
    """Evaluate both controls of `task` (`report(key, model, overrides, label)` records a method's trials)."""
    p = bench.preset
    offset = constant_offset(scorer, pairs)
    base_mode = {"inference_mode": "base", "action_offset": offset}
    scores = []
    for scale in p.constant_scales:
        res = bench.evaluate(task, scorer, "constant_val", "validation", p.val_episodes,
                             {**base_mode, "action_offset_scale": scale})
        scores.append((res.info["success_rate"], -scale, scale))
    scale = max(scores)[2]  # ties → the smaller scale
    out["constant_correction"] = {"offset": offset, "scale": scale,
                                  "validation": {s: rate for rate, _, s in scores}}
    report("constant", scorer, {**base_mode, "action_offset_scale": scale}, "constant")
    report("shuffled_context", scorer, {"guidance_weight": lam, "shuffle_context": True}, "shuffled")
