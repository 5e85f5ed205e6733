"""The simulated reproduction of the paper's experiments (`prefflow-bench`)."""
