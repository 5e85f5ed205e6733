"""Files shipped inside the package (and linked at the top of the source tree): model-card templates and configs.

They live in the package so that a wheel install has them too; `configs/` and `hub_cards/` at the repository root
are links to these folders, for `lerobot-train --config_path=configs/...` from a checkout.
"""

from __future__ import annotations

import os
from pathlib import Path

PACKAGE_ROOT = Path(__file__).resolve().parent


def hub_card_template(name: str) -> Path:
    """`hub_cards/<name>` (override the folder with `PREFFLOW_HUB_CARDS`)."""
    folder = Path(os.environ.get("PREFFLOW_HUB_CARDS", PACKAGE_ROOT / "hub_cards"))
    path = folder / name
    if not path.is_file():
        raise FileNotFoundError(f"Card template {path} not found: reinstall lerobot_policy_prefflow, or point "
                                "PREFFLOW_HUB_CARDS at a folder holding the templates of its hub_cards/.")
    return path


def config_file(relative: str) -> Path:
    """A shipped config, e.g. `config_file("sim/base_pi05_small.json")`."""
    path = PACKAGE_ROOT / "configs" / relative
    if not path.is_file():
        raise FileNotFoundError(f"Config {path} not found: reinstall lerobot_policy_prefflow.")
    return path
