"""Benchmarks and diagnostics: scripts, not tests (docs/benchmarks.md).

Run any of them from the repository root, as a module or as a file:

    python -m benchmarks.sweep --grid configs/sweeps/guidance_sweep.json --policy.path=<checkpoint>
    python benchmarks/latency.py --repeats 60

Every script answers `--help` without importing torch or LeRobot; `benchmarks.common` holds what they share.
"""
