"""`prefflow-pairs`: convert takeover recordings (+ expert demos) into a pairs dataset; see `data/convert.py`.

Run it as `prefflow-pairs ...`, or sharded: `accelerate launch [--cpu] --num_processes N -m
lerobot_prefflow.scripts.prefflow_pairs ...`.
"""

from __future__ import annotations

import logging
import sys
from collections.abc import Sequence

from ..data.pairs_config import PairsConfig, PairsError


def parse_args(argv: Sequence[str] | None = None) -> PairsConfig:
    import draccus

    return draccus.parse(config_class=PairsConfig, args=list(sys.argv[1:] if argv is None else argv))


def main(argv: Sequence[str] | None = None) -> int:
    cfg = parse_args(argv)  # before the imports below, so that --help is quick
    from ..base import BaseResolutionError
    from ..data.convert import run
    from ..data.robot_chunks import IncompatibleBaseError

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        run(cfg)
    except (PairsError, IncompatibleBaseError, BaseResolutionError) as err:
        print(f"prefflow-pairs: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
