"""Disjoint seed ranges, one per purpose, in one place.

Every episode of the benchmark is identified by one integer seed: it fixes the port pose, the start pose and
(for the scripted expert) the perception noise and speed profile. Purposes never share seeds, so a policy is never
evaluated on an episode whose port pose it saw in its demos or in its takeover data.

| purpose     | first seed | typical use                                                        |
|-------------|-----------:|--------------------------------------------------------------------|
| demos       |          0 | `prefflow-sim demos` (expert demonstrations, split=demo)            |
| takeovers   |    100_000 | `prefflow-sim takeovers` (frozen policy + scripted takeovers)       |
| validation  |    200_000 | model selection, guidance-weight sweeps                            |
| evaluation  |    300_000 | reported numbers: `lerobot-eval ... --seed=300000`                  |
| final       |    400_000 | Table I at 10 flow steps (`prefflow-bench --preset=table1`) only   |

The evaluation range has scored many settings of this project over its history (every sim version, several
PreferenceFlow settings at 10 steps), so the final table draws from ``final``, which nothing else touches: no
preset but the final one evaluates there, and no choice (λ, scale, grid) is made on it.

Each range holds ``SEED_RANGE_SIZE`` seeds. ``--seed-offset`` on the CLI shifts within a range.
"""

from __future__ import annotations

SEED_RANGE_SIZE = 100_000

DEMO_SEED_BASE = 0
TAKEOVER_SEED_BASE = 100_000
VALIDATION_SEED_BASE = 200_000
EVAL_SEED_BASE = 300_000
FINAL_SEED_BASE = 400_000

SEED_BASES: dict[str, int] = {
    "demos": DEMO_SEED_BASE,
    "takeovers": TAKEOVER_SEED_BASE,
    "validation": VALIDATION_SEED_BASE,
    "evaluation": EVAL_SEED_BASE,
    "final": FINAL_SEED_BASE,
}

# The scripted expert draws its own noise from a stream that is disjoint from the env's.
EXPERT_SEED_SALT = 7_919


def episode_seeds(purpose: str, n_episodes: int, offset: int = 0) -> list[int]:
    """The ``n_episodes`` seeds of ``purpose`` starting ``offset`` seeds into its range."""
    if purpose not in SEED_BASES:
        raise ValueError(f"unknown seed purpose {purpose!r}; choose one of {sorted(SEED_BASES)}")
    if offset < 0 or offset + n_episodes > SEED_RANGE_SIZE:
        raise ValueError(
            f"seeds {offset}..{offset + n_episodes - 1} fall outside the {purpose!r} range of {SEED_RANGE_SIZE} "
            "seeds; lower --seed-offset or --episodes"
        )
    base = SEED_BASES[purpose]
    return [base + offset + i for i in range(n_episodes)]


def seed_purpose(seed: int) -> str:
    """Which purpose a seed belongs to (raises for seeds outside every range)."""
    for name, base in SEED_BASES.items():
        if base <= seed < base + SEED_RANGE_SIZE:
            return name
    raise ValueError(f"seed {seed} lies outside every purpose range")
