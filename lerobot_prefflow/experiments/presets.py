"""Benchmark presets: how much data, training and evaluation each stage gets."""

from __future__ import annotations

import json
import re
from dataclasses import MISSING, asdict, dataclass, field, fields


@dataclass(frozen=True)
class Preset:
    name: str
    tasks: tuple[str, ...]
    demos: int  # expert demonstrations per task (base training + zero-gradient anchors)
    base_steps: int  # pi05_small training steps per task
    base_batch: int
    takeover_episodes: int  # takeover rollouts of the frozen base per task
    failed_rollouts: int  # failed base rollouts for the QGF critic
    scorer_steps: int
    scorer_batch: int
    bc_steps: int  # Intervention BC fine-tuning steps
    val_episodes: int  # validation trials for choosing λ (disjoint seeds)
    eval_episodes: int  # reported trials per task and method
    guidance_grid: tuple[float, ...]  # λ candidates (validation picks one)
    data_sizes: tuple[int, ...]  # takeover episodes for the data-quantity figure
    training_seeds: tuple[int, ...] = (0,)
    episode_length: int | None = None  # None: the env's default (10 s)
    image_size: int = 64
    latency_repeats: int = 30
    videos: int = 1  # frozen-vs-guided episode videos per task
    ablations: bool = True  # False: Table I only (frozen, Intervention BC, QGF, PreferenceFlow)
    baselines: bool = True  # False: no Intervention BC or QGF (Table I is the frozen base against PreferenceFlow)
    # True: the base stage loads the package's trained base of each task (shipped_base.py) instead of training
    # one; `demos`, recorded all the same, then only give the pairs their zero-gradient anchors.
    shipped_base: bool = False
    gate_drift_after: int | None = None  # takeover gate: steps before "drifting away" counts (None: the sim's)
    # Euler steps of the deployed sampler, the same for every method (frozen, BC, QGF, PreferenceFlow): pi05's
    # default. The 1-step benchmark of docs/results.md §2e–§0e predates the base fix of docs/flow_steps_base.md
    # (`max_action_dim` 4): with the padded dims' untrained velocity the sim base failed at 10 steps.
    flow_steps: int = 10
    # Evaluation episodes stepped together, one batched policy call per chunk (rollout/evaluation.py): each episode
    # keeps its own noise seed, so outcomes match one-at-a-time evaluation; 2.8x faster at 10 on 2 cores.
    eval_batch_size: int = 10
    # The sim splits the demos and the deployment (takeovers, evaluations) come from; `deploy_cells`: sim v4's
    # cells, whose per-cell detector biases no constant offset corrects (lerobot_prefflow/sim/README.md).
    demo_split: str = "demo"
    deploy_split: str = "deploy"
    # Table IV's constant-correction and shuffled-context controls (experiments/controls.py), those the simulator
    # runs (Meta-World: the constant only); the constant's scale is the best of `constant_scales` on validation seeds.
    controls: bool = False
    constant_scales: tuple[float, ...] = (0.5, 1.0, 2.0)
    # Intervention BC tuned as carefully as λ: a constant learning rate from `bc_lrs` × the steps of
    # `bc_steps_grid` (one training per rate, a checkpoint per step count), chosen on validation seeds; empty
    # `bc_lrs`: one fine-tune of `bc_steps` on the base config's schedule. `bc_mix_demos`: the demos join the
    # takeover segments in the fine-tuning set.
    bc_lrs: tuple[float, ...] = ()
    bc_steps_grid: tuple[int, ...] = ()
    bc_mix_demos: bool = False
    # Table I's other uses of the same scorer: one post-hoc gradient step on the finished chunk
    # (`guidance.schedule=posthoc`, its own λ on validation) and reranking 5 base samples.
    scorer_variants: bool = False
    # λ grids (PreferenceFlow, QGF, the post-hoc step) grow by doubling while their largest λ is the best.
    extend_lambda_grid: bool = False
    # Tuning without a robot (prefflow-tune): this many extra takeover episodes (their own seeds), converted to
    # held-out pairs the scorer never sees; λ is chosen on them offline and deployed beside the rollout-chosen λ.
    tune_episodes: int = 0
    # The feature sources PreferenceFlow's scorer may read, ranked on those held-out pairs (Bradley–Terry loss);
    # the best one is "PreferenceFlow" in every table. Empty: the default source only.
    feature_sources: tuple[str, ...] = ()
    # FlowDAgger (policies/flowdagger) with its steering weight α chosen on validation from this grid.
    flowdagger_alphas: tuple[float, ...] = ()
    # The cross-state objective (an extension of the paper's; `lambda_cross_state`) as its own row.
    cross_state_row: bool = False
    # The seed range (sim/seeds.py) of the reported evaluations; `final` only for the final Table I.
    eval_seeds: str = "evaluation"
    # Minutes a run from nothing took on 2 CPU cores (the console's ETA); None: unknown.
    expected_minutes: float | None = None
    # The simulator the tasks run in: `insertion` (this project's, lerobot_prefflow/sim) or `metaworld` (LeRobot's
    # Meta-World env at a small image size, `--env.type=prefflow_metaworld`; the `[metaworld]` extra).
    env: str = "insertion"
    # Meta-World's takeovers (metaworld/takeover.py, DisagreementTakeover): the L2 gap between the base's and the
    # scripted expert's 4-D actions that hands the robot to the expert, and for how many steps it then holds
    # (None: to the episode's end, as FlowDAgger's handler).
    takeover_threshold: float = 0.5
    takeover_hold_steps: int | None = None
    # `lerobot-train` settings of the base beyond its config file, each `policy.<field>=<value>` (e.g.
    # `--set 'base_overrides=["policy.vision_patch_size=8"]'`): a change to what the base sees or learns, chosen on
    # validation seeds, without a config file of its own. The base stage is rebuilt when they change.
    base_overrides: tuple[str, ...] = ()
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        bad = [o for o in self.base_overrides if not re.fullmatch(r"policy\.[A-Za-z_][\w.]*=.+", str(o))]
        if bad:
            raise ValueError(f"base_overrides {bad}: each must be `policy.<field>=<value>`, a lerobot-train flag "
                             "without its leading `--`, e.g. policy.vision_patch_size=8")

    def to_dict(self) -> dict:
        return asdict(self)


PRESETS: dict[str, Preset] = {
    # The frozen base against PreferenceFlow on USB in about 11 minutes on one CPU core, on the multi-cell gap
    # (`deploy_cells`) that a constant cannot close, with Table IV's two controls (the constant correction and the
    # shuffled context) beside it. The base is the `main` preset's (50 demos, 1,500 steps), shipped in the package
    # (shipped_base.py), so the run starts at the takeovers; every later stage has the `main` preset's sizes,
    # without its Intervention BC and QGF baselines. The scorer reads `prefix_both`, fixed without a ranking stage to
    # stay short: it holds both other sources, the input embeddings that show the cell (a probe decodes it 72 % of
    # the time against 8 % from the hidden states, docs/deploy_cells.md) and the hidden states; table1's offline
    # ranking on held-out takeovers (seed 0) put it first on Ethernet and second on USB.
    "quick": Preset(
        name="quick", tasks=("usb",), demos=50, base_steps=1500, base_batch=32, takeover_episodes=50,
        failed_rollouts=0, scorer_steps=600, scorer_batch=32, bc_steps=0, val_episodes=10, eval_episodes=50,
        guidance_grid=(0.25, 0.5, 1.0, 2.0, 4.0), data_sizes=(0, 50), latency_repeats=10, ablations=False,
        baselines=False, shipped_base=True, deploy_split="deploy_cells", controls=True,
        feature_sources=("prefix_both",), expected_minutes=11,  # docs/quick: 10 min 54 s on one core
    ),
    # The paper's protocol (50 demos, 50 takeover episodes, 50 trials per task and method). On 2 CPU cores, with
    # two tasks built at a time, seed 2 ran from nothing in 105 min (docs/results.md §0d), before QGF's rollouts
    # came in waves until 50 had failed.
    "paper": Preset(
        name="paper", tasks=("ethernet", "usb", "sata", "charger"), demos=50, base_steps=1500, base_batch=32,
        takeover_episodes=50, failed_rollouts=50, scorer_steps=600, scorer_batch=32, bc_steps=400,
        val_episodes=20, eval_episodes=50, guidance_grid=(0.25, 0.5, 1.0, 2.0, 4.0),
        data_sizes=(0, 10, 20, 30, 40, 50), expected_minutes=117,  # seed 2, docs/results.md §0e
    ),
}
# Every stage and every table at toy sizes, the base trained for real (20 steps): a check that the whole pipeline runs,
# in minutes; its numbers are meaningless.
PRESETS["toy"] = Preset(
    name="toy", tasks=("usb",), demos=4, base_steps=20, base_batch=8, takeover_episodes=4, failed_rollouts=2,
    scorer_steps=10, scorer_batch=8, bc_steps=5, val_episodes=1, eval_episodes=2, guidance_grid=(0.5, 2.0),
    data_sizes=(0, 2, 4), episode_length=60, gate_drift_after=20, latency_repeats=5, expected_minutes=6,
)
# Table I of the paper protocol only, on one task: what fits in about an hour on 2 CPU cores.
PRESETS["main"] = Preset(**{**PRESETS["paper"].to_dict(), "name": "main", "tasks": ("usb",),
                            "ablations": False, "data_sizes": (0, 50),
                            "val_episodes": 10, "expected_minutes": 60})


def preset_defaults() -> dict:
    """Every `Preset` setting's default, as a results file holds it (tuples as lists). A results file or task record
    written before a setting existed ran with its default: fill them in before comparing presets."""
    out = {f.name: f.default if f.default is not MISSING else f.default_factory()
           for f in fields(Preset) if f.default is not MISSING or f.default_factory is not MISSING}
    return json.loads(json.dumps(out))


def with_overrides(preset: Preset, settings: list[str]) -> Preset:
    """`preset` with `KEY=VALUE` settings (JSON values; lists become tuples), e.g. a smaller run of the same stages."""
    settable = set(preset.to_dict()) - {"name"}
    changes = {}
    for setting in settings:
        key, sep, value = setting.partition("=")
        if not sep or key not in settable:
            raise ValueError(f"--set {setting!r}: give KEY=VALUE with KEY one of {', '.join(sorted(settable))}")
        try:
            parsed = json.loads(value)
        except json.JSONDecodeError:
            parsed = value  # a bare word, e.g. a task name
        changes[key] = tuple(parsed) if isinstance(parsed, list) else parsed
    return Preset(**{**preset.to_dict(), **changes})


# Sim v4 (issue 20): the paper protocol and `main` on the multi-cell deployment, where each cell's detector is biased
# along its own diagonal, with Table IV's two controls. The demos stay the `demo` split's, so the bases (and demos)
# are the cached ones of `paper` / `main`; `demo_split="demo_cells"` would train bases that saw every cell's look.
PRESETS["paper_cells"] = Preset(**{**PRESETS["paper"].to_dict(), "name": "paper_cells",
                                   "deploy_split": "deploy_cells", "controls": True, "expected_minutes": None})
PRESETS["main_cells"] = Preset(**{**PRESETS["main"].to_dict(), "name": "main_cells",
                                  "deploy_split": "deploy_cells", "controls": True, "expected_minutes": None})

# Table I at pi05's 10 flow steps (issue 29): the four shipped bases on the multi-cell gap a constant cannot close,
# every baseline tuned on validation seeds, Table IV's controls, and the final seed range nothing else touches.
# One run per training seed (`--seed`); `python -m lerobot_prefflow.experiments.seeds` pairs the seeds' results.
PRESETS["table1"] = Preset(**{**PRESETS["paper"].to_dict(), "name": "table1", "deploy_split": "deploy_cells",
                              "shipped_base": True, "controls": True, "ablations": False, "scorer_variants": True,
                              "data_sizes": (0, 50), "eval_seeds": "final", "bc_lrs": (1e-4, 3e-4),
                              "bc_steps_grid": (200, 400), "bc_mix_demos": True, "extend_lambda_grid": True,
                              "tune_episodes": 20,
                              "feature_sources": ("prefix_hidden_states", "prefix_embeddings", "prefix_both"),
                              "flowdagger_alphas": (0.25, 0.5, 0.75, 1.0), "cross_state_row": True,
                              "expected_minutes": None})

# Meta-World through LeRobot's own env (issue 34), any v3 task by name (`--tasks=assembly-v3`): a base trained on a
# few dozen scripted-expert demos, FlowDAgger's disagreement takeovers, and every deployment through `lerobot-eval
# --env.type=prefflow_metaworld` (experiments/metaworld_pipeline.py). Table I's frozen base, PreferenceFlow and
# FlowDAgger with λ and α chosen on validation seeds, and Table IV's constant correction (a checkpoint whose
# postprocessor adds the offset, its scale chosen on validation seeds; Meta-World runs no shuffled-context control);
# no latency stage and no videos of its own (lerobot-eval keeps each evaluation's first videos in its stage
# folder). The demos' count and the base's steps are the numbers to change, on validation seeds, when the base
# succeeds too often or too rarely.
PRESETS["metaworld"] = Preset(
    name="metaworld", tasks=("assembly-v3",), demos=30, base_steps=1500, base_batch=32, takeover_episodes=50,
    failed_rollouts=0, scorer_steps=600, scorer_batch=32, bc_steps=0, val_episodes=10, eval_episodes=50,
    guidance_grid=(0.25, 0.5, 1.0, 2.0, 4.0), data_sizes=(0, 50), latency_repeats=0, videos=0, ablations=False,
    baselines=False, flowdagger_alphas=(0.25, 0.5, 0.75, 1.0), controls=True, env="metaworld",
)
