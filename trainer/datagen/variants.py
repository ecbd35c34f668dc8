"""The datasets' names and defaults, without the simulators: the command line builds its parsers from these, so
`trainer --help` imports neither MuJoCo nor gymnasium."""

from __future__ import annotations

# FrankaKitchen splits (trainer.datagen.kitchen).
KITCHEN_VARIANTS = ("complete", "partial", "mixed")
# Std of the Gaussian action noise (action units). At 0.05 the controller still finishes all four tasks within the
# 280-step limit (trainer.experiments.kitchen_learnability's controller check measures how often).
KITCHEN_NOISE = 0.05

# PointMaze layouts and behaviour mixes (trainer.datagen.pointmaze).
MAZES = {"umaze": "PointMaze_UMaze-v3", "medium": "PointMaze_Medium-v3"}
POINTMAZE_VARIANTS = ("expert", "noisy", "mixed")
