"""bench.warm and bench.ood run end to end on the tiny model and write the JSON docs/benchmarks.md quotes (the
figures come from full runs on trained models, not from here)."""

from __future__ import annotations

import json
from pathlib import Path


def test_warm_benchmark_rolls_out_cold_and_warm_over_http(tiny_models, tmp_path: Path) -> None:
    from bench import warm as bench_warm

    out = tmp_path / "warm.json"
    argv = ["--model", str(tiny_models["irvs"]), "--cold-steps", "2,4", "--warm-steps", "1", "--first-steps", "4",
            "--chains", "4", "--episodes", "3", "--json", str(out)]  # fmt: skip
    assert bench_warm.main(argv) == 0
    report = json.loads(out.read_text())
    rows = {(r["start"], r["steps"]): r for r in report["results"]}
    assert set(rows) == {("cold", 2), ("cold", 4), ("warm", 1)}
    assert rows["cold", 2]["warm_fraction"] == 0 and rows["cold", 4]["steps_per_action"] == 4
    warm = rows["warm", 1]
    # Every request after an episode's first starts warm; the first asks --first-steps.
    assert warm["warm_fraction"] == (warm["actions"] - 3) / warm["actions"]
    assert warm["steps_per_action"] == (4 * 3 + (warm["actions"] - 3)) / warm["actions"]


def test_ood_benchmark_rates_the_served_flag_and_every_level(
    tiny_models, tiny_dataset, tmp_path: Path
) -> None:
    from bench import ood as bench_ood
    from service.protocol.card import OOD_LEVELS

    out = tmp_path / "ood.json"
    data = str(tiny_dataset)
    argv = ["--model", str(tiny_models["irvs"]), "--held-out", data, "--other", data, "--states", "64",
            "--rollouts", "2", "--parallel", "2", "--json", str(out)]  # fmt: skip
    assert bench_ood.main(argv) == 0
    report = json.loads(out.read_text())
    served = report["served"]
    # Every far state is flagged, by the observation check; the training data's states are within its range.
    assert served["far (20 sigma)"]["flagged"] == served["far (20 sigma)"]["by_observation_check"] == 1.0
    assert served["very far (1e6 sigma)"]["flagged"] == 1.0
    assert (
        served["held-out"]["by_observation_check"] == 0.0
        and served["held-out"]["distance_sigmas"]["max"] == 0
    )
    assert served["rollouts"]["states"] > 0 and 0.0 <= served["rollouts"]["flagged"] <= 1.0
    # How far past the range the states lie, at each distance an --ood-sigma could name; the energies' spread.
    assert (
        served["far (20 sigma)"]["beyond_sigmas"]["15"] == 1.0
        and served["held-out"]["beyond_sigmas"]["0.5"] == 0
    )
    q = served["rollouts"]["energy_quantiles"]
    assert q["0.1"] <= q["0.5"] <= q["0.9"]
    assert report["rollouts"]["episodes"] == 2
    assert [row["level"] for row in report["energy_levels"]] == list(OOD_LEVELS)
    for row in report["energy_levels"]:
        assert row["lower"] < row["upper"] and 0.0 <= row["false_positive_rate"] <= 1.0
        # The same states on both sides: the flag fires as often on either.
        assert row["true_positive_rate"][data] == row["false_positive_rate"]
    assert abs(report["auroc"][data] - 0.5) < 1e-9
