"""The shared-settings check on tiny data: every row for every method on the selection seed and episodes; the
today's-settings row is the protocol's own selection fit; the table averages over seeds."""

from __future__ import annotations

import pytest

from trainer.experiments.robotic.configuration import DatasetSpec, RoboticConfig
from trainer.experiments.robotic.data import generate
from trainer.experiments.robotic.protocol import fit_cached
from trainer.experiments.robotic.settings import SETTINGS_ROWS, run_settings, settings_table


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    spec = DatasetSpec("pm-tiny", "pointmaze", "mixed", 3)
    cfg = RoboticConfig(
        datasets=[spec],
        cpu_seconds=0.3,
        curve_fractions=(),
        selection_episodes=2,
        eta_grid={"rvs": (1.0, 10.0)},
    )
    return cfg, spec, generate(spec, tmp_path_factory.mktemp("data"), progress=False)[0]


def test_every_row_for_every_method_on_selection_seeds(tiny, tmp_path):
    cfg, spec, path = tiny
    seen = []
    results = run_settings(
        cfg,
        [(spec, path)],
        tmp_path,
        seeds=(100,),
        algos=("bc", "rvs"),
        on_cell=lambda r: seen.append((len(r["cells"]), r["complete"])),
    )
    # Each write says how far the run got.
    assert seen == [(n, n == 6) for n in range(1, 7)] and results["planned_cells"] == 6
    assert {(c["algo"], c["row"]) for c in results["cells"]} == {
        (algo, row.name) for algo in ("bc", "rvs") for row in SETTINGS_ROWS
    }
    rvs = [c for c in results["cells"] if c["algo"] == "rvs"]
    assert all(c["eta_inv"] in (1.0, 10.0) and set(c["selection_returns"]) == {"1.0", "10.0"} for c in rvs)
    assert all(c["eta_inv"] is None for c in results["cells"] if c["algo"] == "bc")
    # The cosine row is today's settings: the protocol's own selection fit, found in the cache.
    protocol = fit_cached(cfg, spec.name, path, "bc", cfg.selection_seed, tmp_path)
    today = next(c for c in results["cells"] if c["algo"] == "bc" and c["row"] == SETTINGS_ROWS[1].name)
    assert today["steps"] == protocol["steps"]
    table = "\n".join(settings_table(results))
    assert "| pm-tiny | bc |" in table and "(n=1)" in table
