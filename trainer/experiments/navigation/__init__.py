"""The paper's left-most-goal navigation experiments (section 5.1, Figure 4): IRvS against explicit RvS and BC on
discontinuity (delta), dimension (D) and extrapolation (test goal radius epsilon).

`trainer reproduce navigation` generates one dataset per (D, delta) setting, trains every algorithm on every seed,
chooses IRvS's eta_inv on a separate training seed and separate episodes (never the test episodes), rolls the test
episodes out in lockstep (one batched sampler call per step for all live episodes), draws the plots and rewrites
docs/results/navigation.md. Runs are cached in the work folder by their resolved config: a rerun with the same
settings re-evaluates without retraining, so an interrupted run resumes where it stopped.

The modules, each one job, importing only down this list:

* `configuration`: the methods, the experiments, `NavigationConfig` and each run's training config (no torch);
* `protocol`: datasets, fits, cached roll-outs and the eta_inv choice (`Navigation`);
* `plots`: the trajectory and success figures;
* `ablation`: the ablation of the IRvS defaults (it uses the protocol; the protocol never uses it);
* `pipeline`: `run_navigation`, the experiments end to end;
* `report`: the page (`templates/navigation.md`) from the results files alone.
"""
