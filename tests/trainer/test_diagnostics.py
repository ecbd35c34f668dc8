"""Return diagnostics: the model's G against the data's at the same states, and E over G at the data action."""

from __future__ import annotations

import json

import numpy as np
import torch

from trainer.cli import main
from trainer.diagnostics import action_error, dataset_sample, energy_over_return, return_agreement
from trainer.diagnostics import main as diagnostics_main
from trainer.run import load_policy


def test_energy_curve_is_the_network_at_the_data_action(tiny_runs):
    policy = load_policy(tiny_runs["irvs"])
    sample = dataset_sample(policy, 50, seed=0)
    curves = energy_over_return(policy, sample, states=3, points=11)
    assert np.array(curves["energy"]).shape == (3, 11)
    net = policy.algorithm.net
    y = torch.cat([sample.actions[1], torch.tensor([curves["G"][7]])]).view(1, 1, -1)
    with torch.no_grad():
        direct = net.energy(net.encode_obs(sample.obs[1:2]), y)
    assert abs(float(direct) - curves["energy"][1][7]) < 1e-5
    e = np.array(curves["energy"])
    np.testing.assert_allclose(curves["range"], e.max(axis=1) - e.min(axis=1), rtol=1e-6)
    # Models without an energy over G have no curve and (rvs-target, bc) no correlation.
    assert energy_over_return(load_policy(tiny_runs["rvs"]), sample) == {}
    assert return_agreement(load_policy(tiny_runs["bc"]), sample)["correlation"] is None


def test_agreement_is_the_correlation_of_the_chosen_and_data_returns(tiny_runs):
    policy = load_policy(tiny_runs["rvs"])
    sample = dataset_sample(policy, 200, seed=1)
    out = return_agreement(policy, sample)
    chosen = policy.algorithm.choose_return(sample.obs, 0.0).numpy()
    data = sample.returns[:, 0].numpy()
    want = np.corrcoef(chosen, data)[0, 1] if chosen.std() > 0 else 0.0
    assert abs(out["correlation"] - want) < 1e-6 and out["states"] == 200


def test_eval_reports_the_diagnostics(tiny_runs, tmp_path):
    out = tmp_path / "eval.json"
    assert main(["eval", str(tiny_runs["irvs"]), "--episodes", "2", "--quiet", "--out", str(out)]) == 0
    report = json.loads(out.read_text())
    assert -1.0 <= report["diagnostics"]["return_agreement"]["correlation"] <= 1.0
    assert (tmp_path / "eval_energy_over_G.png").stat().st_size > 5_000
    assert main(["eval", str(tiny_runs["bc"]), "--episodes", "2", "--quiet", "--out", str(out)]) == 0
    assert "diagnostics" not in json.loads(out.read_text())


def test_action_error_is_the_squared_error_of_the_chosen_actions(tiny_runs):
    policy = load_policy(tiny_runs["irvs"])
    sample = dataset_sample(policy, 40, seed=2)
    out = action_error(policy, sample, seed=3, num_samples=8, steps=4)
    spec = policy.config.inference.replace(num_samples=8, steps=4, eta_inv=0.0)
    with torch.no_grad():
        chosen = policy.algorithm.act(sample.obs, spec, torch.Generator().manual_seed(3)).action
    per = ((chosen - sample.actions) ** 2).mean(dim=0).numpy()
    np.testing.assert_allclose(out["per_coordinate"], per, rtol=1e-5)
    assert abs(out["mse"] - float(per.mean())) < 1e-6
    assert out["states"] == 40 and out["sampler"] == {"num_samples": 8, "steps": 4}
    # A model that predicts its action (BC) is scored the same way.
    assert action_error(load_policy(tiny_runs["bc"]), sample)["mse"] > 0


def test_runs_table_prints_every_run(tiny_runs, tmp_path, capsys):
    out = tmp_path / "runs.json"
    runs = [str(tiny_runs["irvs"]), str(tiny_runs["bc"])]
    assert diagnostics_main(["--runs", *runs, "--states", "30", "--steps", "3", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "| irvs |" in printed and "| bc |" in printed
    payload = json.loads(out.read_text())["runs"]
    assert payload[runs[1]]["correlation"] is None
    assert payload[runs[0]]["action_error"]["sampler"]["steps"] == 3


def test_minimum_check_compares_the_pick_with_the_data_action_at_its_best_return(tiny_runs):
    from trainer.diagnostics import minimum_check

    policy = load_policy(tiny_runs["irvs"])
    sample = dataset_sample(policy, 30, seed=4)
    out = minimum_check(policy, sample, seed=5, grid=21)
    net = policy.algorithm.net
    g = torch.linspace(-1.0, 1.0, 21)
    with torch.no_grad():
        feat = net.encode_obs(sample.obs)
        y = torch.cat(
            [sample.actions.unsqueeze(1).expand(-1, 21, -1), g.view(1, 21, 1).expand(30, 21, 1)], -1
        )
        data_energy = net.energy(feat, y).amin(dim=1)
        spec = policy.config.inference.replace(eta_inv=0.0, select="argmin")
        pick = policy.algorithm.act(sample.obs, spec, torch.Generator().manual_seed(5)).energy
    assert out["pick_below_data"] == float((pick < data_energy).float().mean())
    assert abs(out["mean_gap"] - float((pick - data_energy).mean())) < 1e-5
    assert minimum_check(load_policy(tiny_runs["bc"]), sample) == {"pick_below_data": None}
