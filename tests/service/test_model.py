"""`service.model.load_model`: every exported algorithm loads with its signature; every bad file is refused with
one sentence that names its problem, and `irvs-service inspect` exits 2 with it."""

from __future__ import annotations

import json
from pathlib import Path

import onnx
import pytest

from service.cli import main as service_main
from service.inspect import describe_model, main_inspect
from service.model import ModelContractError, expected_signature, load_model
from service.protocol.card import CARD_KEY, SCHEMA_VERSION

EXPECTED = {
    "irvs": (["obs", "action", "ret"], ["energy", "grad_action", "grad_ret"]),
    "ibc": (["obs", "action"], ["energy", "grad_action"]),
    "bc": (["obs"], ["action"]),
    "rvs": (["obs", "eta_inv"], ["action", "ret", "return_logits"]),
    "rvs-target": (["obs"], ["action", "ret"]),
}


def _with_card(src: Path, dst: Path, edit) -> Path:
    """Copy `src` to `dst` with its card JSON passed through `edit(dict) -> dict | None` (None: no card)."""
    proto = onnx.load(str(src))
    props = {p.key: p.value for p in proto.metadata_props}
    del proto.metadata_props[:]
    card = edit(json.loads(props[CARD_KEY]))
    if card is not None:
        entry = proto.metadata_props.add()
        entry.key, entry.value = CARD_KEY, json.dumps(card)
    onnx.save(proto, str(dst))
    return dst


def test_every_algorithm_loads_with_its_signature(tiny_models):
    for algo, path in tiny_models.items():
        model = load_model(path, threads=1)
        card = model.card
        names_in, names_out = EXPECTED[algo]
        assert list(model.inputs) == names_in and list(model.outputs) == names_out
        assert model.inputs["obs"] == (None, card.obs_dim)
        want_in, want_out = expected_signature(card)
        assert set(want_in) == set(names_in) and set(want_out) == set(names_out)
        if card.is_energy_model:
            assert model.inputs["action"] == (None, None, card.act_dim)
            assert model.outputs["energy"] == (None, None)
            assert model.outputs["grad_action"] == (None, None, card.act_dim)
        else:
            assert model.outputs["action"] == (None, card.act_dim)
        if algo == "irvs":
            assert model.inputs["ret"] == model.outputs["grad_ret"] == (None, None, 1)
        if algo == "rvs":
            assert model.inputs["eta_inv"] == (1,)
            assert model.outputs["return_logits"] == (None, 11)


def _refused(path: Path, match: str) -> str:
    with pytest.raises(ModelContractError, match=match) as info:
        load_model(path)
    message = str(info.value)
    assert "\n" not in message and "Traceback" not in message
    return message


def test_missing_file_is_refused(tmp_path):
    _refused(tmp_path / "absent.onnx", "does not exist")


def test_a_file_that_is_not_onnx_is_refused(tmp_path):
    for name, data in [
        ("text.onnx", b"this is not a model\n"),
        ("json.onnx", json.dumps({"algorithm": "irvs"}).encode()),
        ("empty.onnx", b""),
        ("zip.onnx", b"PK\x03\x04" + bytes(200)),
    ]:
        (tmp_path / name).write_bytes(data)
        _refused(tmp_path / name, "is not an ONNX model file")


def test_a_truncated_file_is_refused(tiny_models, tmp_path):
    data = tiny_models["irvs"].read_bytes()
    for fraction in (0.05, 0.3, 0.6, 0.9, 0.999):
        path = tmp_path / f"cut-{fraction}.onnx"
        path.write_bytes(data[: int(len(data) * fraction)])
        _refused(path, "truncated or corrupted")


def test_a_file_without_a_card_is_refused(tiny_models, tmp_path):
    path = _with_card(tiny_models["irvs"], tmp_path / "nocard.onnx", lambda card: None)
    _refused(path, f"has no model card .*{CARD_KEY}")


def test_a_card_of_another_schema_version_is_refused(tiny_models, tmp_path):
    path = _with_card(
        tiny_models["irvs"],
        tmp_path / "next.onnx",
        lambda card: {**card, "schema_version": SCHEMA_VERSION + 1},
    )
    message = _refused(path, f"schema version {SCHEMA_VERSION + 1} is not supported")
    assert "re-export" in message


def test_a_card_of_schema_1_still_loads_without_the_observation_range(tiny_models, tmp_path):
    def first_schema(card: dict) -> dict:
        old = {k: v for k, v in card.items() if k not in ("obs_low", "obs_high")}
        levels = {"0.5", "0.75", "0.9", "0.95", "0.975", "0.99", "0.995", "0.999"}  # the upper ones only
        quantiles = {k: v for k, v in old["energy_quantiles"]["quantiles"].items() if k in levels}
        return {
            **old,
            "schema_version": 1,
            "energy_quantiles": {**old["energy_quantiles"], "quantiles": quantiles},
        }

    card = load_model(_with_card(tiny_models["irvs"], tmp_path / "v1.onnx", first_schema), threads=1).card
    assert card.schema_version == 1 and card.obs_low is None and card.energy_quantiles is not None


def test_an_invalid_card_is_refused(tiny_models, tmp_path):
    path = _with_card(tiny_models["bc"], tmp_path / "bad.onnx", lambda card: {**card, "act_dim": "two"})
    _refused(path, "invalid model card .*act_dim")


@pytest.mark.parametrize(
    "algo,edit,match",
    [
        (
            "irvs",
            {
                "obs_dim": 3,
                "obs_mean": [0.0] * 3,
                "obs_std": [1.0] * 3,
                "obs_low": [0.0] * 3,
                "obs_high": [1.0] * 3,
            },
            "input 'obs' has shape",
        ),
        ("ibc", {"act_dim": 1, "action_low": [-1.0], "action_high": [1.0]}, "input 'action' has shape"),
        # An IBC graph under an IRvS card: the return input is missing.
        (
            "ibc",
            {"algorithm": "irvs", "returns": {"definition": "average", "horizon": 50, "low": 0, "high": 1}},
            "irvs model needs inputs",
        ),
        ("irvs", {"algorithm": "bc"}, "bc model needs inputs"),
        ("rvs-target", {"algorithm": "rvs"}, "rvs model needs inputs"),
        (
            "bc",
            {"act_dim": 3, "action_low": [-1.0] * 3, "action_high": [1.0] * 3},
            "output 'action' has shape",
        ),
    ],
)
def test_a_graph_that_does_not_match_its_card_is_refused(tiny_models, tmp_path, algo, edit, match):
    path = _with_card(tiny_models[algo], tmp_path / "mismatch.onnx", lambda card: {**card, **edit})
    message = _refused(path, match)
    assert "does not match its card" in message


def test_a_graph_with_a_fixed_batch_is_refused(tiny_models, tmp_path):
    proto = onnx.load(str(tiny_models["bc"]))
    proto.graph.input[0].type.tensor_type.shape.dim[0].dim_value = 4
    onnx.save(proto, str(tmp_path / "fixed.onnx"))
    _refused(tmp_path / "fixed.onnx", r"input 'obs' has shape \[4, 2\], expected \[dynamic, 2\]")


def test_inspect_prints_card_and_signature(tiny_models, capsys):
    text = describe_model(tiny_models["irvs"])
    assert "algorithm  irvs" in text
    assert "input  action         float32 [batch, chains, 2]" in text
    assert "output grad_ret       float32 [batch, chains, 1]" in text
    assert f'"schema_version": {SCHEMA_VERSION}' in text
    assert service_main(["inspect", str(tiny_models["rvs"])]) == 0
    out = capsys.readouterr().out
    assert "input  eta_inv        float32 [1]" in out and '"algorithm": "rvs"' in out
    assert main_inspect([str(tiny_models["bc"]), "--card-json"]) == 0
    assert json.loads(capsys.readouterr().out)["algorithm"] == "bc"


def test_inspect_of_a_bad_file_exits_2_with_one_line(tmp_path, capsys):
    (tmp_path / "x.onnx").write_bytes(b"not a model")
    assert service_main(["inspect", str(tmp_path / "x.onnx")]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert captured.err.strip().count("\n") == 0
    assert "is not an ONNX model file" in captured.err


def test_a_card_that_is_not_json_is_refused(tiny_models, tmp_path):
    proto = onnx.load(str(tiny_models["bc"]))
    proto.metadata_props[0].value = "{not json"
    onnx.save(proto, str(tmp_path / "garbled.onnx"))
    _refused(tmp_path / "garbled.onnx", "unreadable model card")


def test_available_cores_respects_a_cgroup_cpu_quota(tmp_path):
    from service.protocol.host import available_cores, cgroup_cpu_quota

    assert cgroup_cpu_quota(tmp_path) is None  # nothing readable: no quota
    (tmp_path / "cpu.max").write_text("max 100000\n")
    assert cgroup_cpu_quota(tmp_path) is None
    (tmp_path / "cpu.max").write_text("150000 100000\n")
    assert cgroup_cpu_quota(tmp_path) == 1.5
    assert available_cores(tmp_path) == 1  # 1.5 cores: a second thread would be throttled
    (tmp_path / "cpu.max").unlink()
    v1 = tmp_path / "cpu"
    v1.mkdir()
    (v1 / "cpu.cfs_quota_us").write_text("-1\n")
    (v1 / "cpu.cfs_period_us").write_text("100000\n")
    assert cgroup_cpu_quota(tmp_path) is None
    (v1 / "cpu.cfs_quota_us").write_text("400000\n")
    assert cgroup_cpu_quota(tmp_path) == 4.0
    assert 1 <= available_cores(tmp_path) <= 4
