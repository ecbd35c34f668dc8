"""The datasets' names and defaults, without the simulators: the command line builds its parsers from these, so
`trainer --help` imports neither MuJoCo nor gymnasium."""

from __future__ import annotations

# FrankaKitchen splits (trainer.datagen.kitchen).
KITCHEN_VARIANTS = ("complete", "partial", "mixed")
# Std of the Gaussian action noise (action units). At 0.05 the controller still finishes all four tasks within the
# 280-step limit (trainer.experiments.kitchen_learnability's controller check measures how often).
KITCHEN_NOISE = 0.05
# The version in the kitchen datasets' ids (irvs/kitchen/<variant>-v<N>). v3: the microwave's grip point slides
# along its handle bar to the hand's height; v2: the Markov controller, other objects worked; v1: step-timed
# phases, other objects touched; v0: random subsets of the target tasks in random orders.
KITCHEN_ID_VERSION = 3

# PointMaze layouts and behaviour mixes (trainer.datagen.pointmaze).
MAZES = {"umaze": "PointMaze_UMaze-v3", "medium": "PointMaze_Medium-v3"}
POINTMAZE_VARIANTS = ("expert", "noisy", "mixed")
