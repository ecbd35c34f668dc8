"""The robotic results: PointMaze and FrankaKitchen datasets made here; IRvS against IBC, BC, RvS and d3rlpy's
IQL, TD3+BC and CQL at an equal CPU budget.

`trainer reproduce robotic` (1) checks the scripted kitchen controller over seeded (initial-state noise, no
action noise) episodes, (2) generates the datasets, (3) for every dataset: trains every method on a separate
selection seed and picks eta_inv (IRvS, RvS) on separate selection episodes, then trains every method on each test
seed for the same CPU seconds (process time, one torch thread), saving it at fractions of the budget, and
evaluates the final model on the test episodes and the earlier ones on fewer (the learning curve), (4) writes
docs/results/robotic.md, docs/results/robotic/results.json (one row per dataset, method and seed) and one
learning-curve PNG per dataset.

Every fit and every evaluation is cached under WORK (keyed by what it depends on), so a stopped run resumes
where it was and `--doc-only` rewrites the page from the results JSON without training.

The modules, each one job, importing only down this list:

* `configuration`: the methods, the env-seed ranges and `RoboticConfig` (no torch);
* `data`: the kitchen controller check and the datasets;
* `protocol`: fits, evaluations, the eta_inv choice (`pick_eta`), test rows and the kitchen model;
* `graph`: the whole run as one task graph, and its timings;
* `ablation`: IRvS with one setting changed per row (it uses the protocol; the protocol never uses it);
* `settings`: a shared setting (the learning-rate schedule, the obs std floor) for every project method on
  selection seeds before it becomes a default (it uses the protocol, as the ablation does);
* `report`: the page (`templates/robotic.md`), its tables, claims and curves, from the results JSON alone.
"""
