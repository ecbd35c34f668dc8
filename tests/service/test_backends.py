"""The sampler's engines: CPU detection, the precision choice, and parity of every engine with fp32 ONNX Runtime
(graph outputs, and the sampler's chosen actions under a fixed initial draw and noise)."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from service.backends import (
    OpenVinoEngine,
    OrtEngine,
    choose_precision,
    cpu_features,
    has_int8_dot,
    openvino_version,
    ort_session,
)
from service.model import load_model
from service.protocol.sampler import SamplerSpec
from service.sampler import Sampler

HAVE_BF16 = cpu_features() != "none" and openvino_version() is not None
needs_openvino = pytest.mark.skipif(openvino_version() is None, reason="the openvino extra is not installed")
needs_bf16 = pytest.mark.skipif(not HAVE_BF16, reason="needs OpenVINO and a CPU with AMX or AVX512_BF16")

# Parity tolerance of a reduced precision's chosen actions against fp32's, as a fraction of the action range
# (max over action dims): at least MIN_CLOSE of the states within TOL_STATE, the median state within TOL_MEDIAN.
# int8 moves energies enough to flip the argmin between near-equal chains of some states (a whole jump to
# another chain), so it is held to a share of states; bf16 to every state.
TOL_STATE = 0.05
MIN_CLOSE = {"bf16": 1.0, "int8": 0.6}
TOL_MEDIAN = {"bf16": 0.01, "int8": 0.01}


@pytest.mark.parametrize(
    ("flags", "want"),
    [
        ("fpu sse avx512f avx512_bf16 amx_bf16 amx_tile amx_int8", "amx"),
        ("fpu sse avx512f avx512_bf16 avx512_vnni", "avx512_bf16"),
        ("fpu sse avx2", "none"),
    ],
)
def test_cpu_features_read_the_flags(tmp_path, flags, want):
    info = tmp_path / "cpuinfo"
    info.write_text(f"processor\t: 0\nflags\t\t: {flags}\n\nprocessor\t: 1\nflags\t\t: {flags}\n")
    assert cpu_features(info) == want
    assert cpu_features(tmp_path / "missing") == "none"


@pytest.mark.parametrize(
    ("flags", "want"),
    [
        ("fpu avx512f avx512_vnni", True),
        ("fpu avx2 avx_vnni", True),
        ("fpu amx_int8", True),
        ("fpu avx2", False),
    ],
)
def test_int8_dot_products_read_the_flags(tmp_path, flags, want):
    info = tmp_path / "cpuinfo"
    info.write_text(f"processor\t: 0\nflags\t\t: {flags}\n")
    assert has_int8_dot(info) is want
    assert has_int8_dot(tmp_path / "missing") is False


def test_precision_choice_falls_back_and_says_why():
    none_valid = {"fp32": True}
    bf16_valid = {"fp32": True, "bf16": True}
    both = {"fp32": True, "bf16": True, "int8": True}
    # auto picks the fastest validated precision the machine runs.
    assert choose_precision("auto", validated=both, features="amx", openvino="2026.5.0").precision == "bf16"
    assert choose_precision("auto", validated=both, features="none", openvino="2026.5.0").precision == "int8"
    assert (
        choose_precision("auto", validated=bf16_valid, features="avx512_bf16", openvino="x").precision
        == "bf16"
    )
    choice = choose_precision("auto", validated=bf16_valid, features="none", openvino="2026.5.0")
    assert choice.precision == "fp32" and "lacks" in choice.reason and "none" in choice.reason
    choice = choose_precision("auto", validated=none_valid, features="amx", openvino="2026.5.0")
    assert choice.precision == "fp32" and "validates no reduced precision" in choice.reason
    # An explicit request is served where the machine can, with a note when the card did not validate it.
    choice = choose_precision("bf16", validated=none_valid, features="amx", openvino="2026.5.0")
    assert choice.precision == "bf16" and "does not record" in choice.reason
    choice = choose_precision("bf16", validated=bf16_valid, features="amx", openvino=None)
    assert choice.precision == "fp32" and "not installed" in choice.reason
    choice = choose_precision("bf16", validated=bf16_valid, features="none", openvino="2026.5.0")
    assert choice.precision == "fp32" and "no AMX or AVX512_BF16" in choice.reason
    assert choose_precision("fp32", validated=both, features="amx", openvino="x").precision == "fp32"
    with pytest.raises(ValueError, match="precision must be one of"):
        choose_precision("fp16", validated=both)


def test_explicit_models_are_served_in_fp32(tiny_models):
    model = load_model(tiny_models["bc"], threads=1, precision="bf16")
    assert model.precision == "fp32" and model.engine is None and "explicit" in model.precision_reason


def test_the_load_log_says_which_precision_was_chosen(tiny_models, caplog):
    with caplog.at_level(logging.INFO, logger="service.model"):
        model = load_model(tiny_models["irvs"], threads=1, precision="auto")
    assert model.precision == "fp32"  # the tiny model's card validates nothing
    assert any("precision auto: fp32" in r.getMessage() for r in caplog.records)


def _feeds(card, batch=5, chains=16, seed=0):
    rng = np.random.default_rng(seed)
    feeds = {
        "obs": (np.asarray(card.obs_mean) + rng.standard_normal((batch, card.obs_dim))).astype(np.float32),
        "action": rng.uniform(-1.05, 1.05, (batch, chains, card.act_dim)).astype(np.float32),
    }
    if card.algorithm == "irvs":
        feeds["ret"] = rng.uniform(-1.05, 1.05, (batch, chains, 1)).astype(np.float32)
    return feeds


@needs_openvino
@pytest.mark.parametrize("algo", ["irvs", "ibc"])
def test_openvino_fp32_equals_onnx_runtime(tiny_models, algo):
    """OpenVINO in fp32 on the untied graph gives ONNX Runtime's energies and gradients (the weight-sharing
    workaround in service.backends is what makes the gradients right)."""
    data = tiny_models[algo].read_bytes()
    card = load_model(tiny_models[algo], threads=1).card
    feeds = _feeds(card)
    want = OrtEngine(ort_session(data, 1), 1).run(feeds)
    got = OpenVinoEngine(data, 1, "fp32").run(feeds)
    for name, ref in want.items():
        np.testing.assert_allclose(got[name], ref, rtol=1e-4, atol=1e-5 * float(np.abs(ref).max()))


@pytest.mark.parametrize("precision", [pytest.param("bf16", marks=needs_bf16), "int8"])
@pytest.mark.parametrize("algo", ["irvs", "ibc"])
def test_reduced_precision_picks_the_actions_of_fp32(tiny_models, algo, precision):
    """Same initial chains and noise: the chosen actions stay within the stated tolerance of fp32's, and the
    engine really is the reduced one (its raw outputs differ from fp32's)."""
    fp32 = load_model(tiny_models[algo], threads=1, precision="fp32")
    low_p = load_model(tiny_models[algo], threads=1, precision=precision)
    assert low_p.precision == precision and low_p.engine.precision == precision
    card = fp32.card
    batch, chains, steps = 16, 16, 30
    spec = SamplerSpec(steps=steps, num_samples=chains)
    dim = card.act_dim + (1 if algo == "irvs" else 0)
    rng = np.random.default_rng(4)
    obs = (np.asarray(card.obs_mean) + rng.standard_normal((batch, card.obs_dim))).astype(np.float32)
    low, high = spec.box
    init = rng.uniform(low, high, size=(batch, chains, dim)).astype(np.float32)
    noise = rng.standard_normal(size=(steps, batch, chains, dim)).astype(np.float32)

    want = Sampler(fp32).sample(obs, spec, init=init.copy(), noise=noise)
    got = Sampler(low_p).sample(obs, spec, init=init.copy(), noise=noise)
    span = np.asarray(card.action_high) - np.asarray(card.action_low)
    err = (np.abs(got.actions - want.actions) / span).max(axis=1)
    assert np.mean(err <= TOL_STATE) >= MIN_CLOSE[precision], err
    assert np.median(err) <= TOL_MEDIAN[precision], err

    feeds = _feeds(card)
    ref, have = fp32.engine.run(feeds), low_p.engine.run(feeds)
    assert np.abs(have["energy"] - ref["energy"]).max() > 0  # not the fp32 graph in disguise


@pytest.mark.parametrize("precision", [pytest.param("bf16", marks=needs_bf16), "int8"])
def test_a_reduced_precision_selects_on_fp32_energies(tiny_models, precision):
    """The final energies, which select the chain, are fp32's: the energies a reduced-precision call returns are
    fp32's energies of the chains it chose, and selecting on the reduced energies changes them."""
    model = load_model(tiny_models["irvs"], threads=1, precision=precision)
    assert model.reference_engine is not None and model.reference_engine.precision == "fp32"
    card = model.card
    spec = SamplerSpec(steps=20, num_samples=16)
    obs = (np.asarray(card.obs_mean) + np.random.default_rng(1).standard_normal((8, card.obs_dim))).astype(
        np.float32
    )
    fp32_chosen = Sampler(model).sample(obs, spec, seed=3)
    raw = Sampler(model, fp32_selection=False).sample(obs, spec, seed=3)
    assert not np.array_equal(fp32_chosen.energies, raw.energies)
    norm = card.normalization
    feeds = {
        "obs": obs,
        "action": norm.normalize_action(fp32_chosen.actions).astype(np.float32)[:, None, :],
        "ret": norm.normalize_return(fp32_chosen.returns).astype(np.float32).reshape(-1, 1, 1),
    }
    want = model.reference_engine.run(feeds)["energy"][:, 0]
    # Actions are clipped to the raw bounds after selection; chains inside the bounds give back their energy.
    inside = (np.abs(feeds["action"][:, 0]) < 1 - 1e-5).all(axis=1)
    assert inside.sum() >= 2
    np.testing.assert_allclose(fp32_chosen.energies[inside], want[inside], rtol=1e-4, atol=1e-5)
