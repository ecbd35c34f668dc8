"""irvs trainer: datasets, models, algorithms, training loop, export and evaluation."""
