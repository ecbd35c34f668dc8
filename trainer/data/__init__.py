"""Offline datasets: loading (Minari, D4RL-style HDF5), returns, normalisation, batches."""
