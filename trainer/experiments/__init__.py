"""Reproductions of the paper's experiments, each regenerating its doc under docs/results/."""
