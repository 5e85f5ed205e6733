"""Console entry points (`prefflow-pairs`, `prefflow-push`, `prefflow-sim`, `prefflow-bench`): argument parsing and
exit codes only; the work is done by the modules they call."""
