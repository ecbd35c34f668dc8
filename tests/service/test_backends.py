"""The sampler's engines: CPU detection, the precision choice, and parity of every engine with fp32 ONNX Runtime
(graph outputs, and the sampler's chosen actions under a fixed initial draw and noise)."""

from __future__ import annotations

import json
import logging

import numpy as np
import onnx
import pytest

from service.backends import (
    OpenVinoEngine,
    OrtEngine,
    choose_precision,
    fastest_choice,
    openvino_version,
    ort_session,
)
from service.model import load_model
from service.protocol.card import CARD_KEY, PrecisionCheck
from service.protocol.host import cpu_features, has_int8_dot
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
    # auto without a reduced candidate serves fp32 as it is (nothing to time).
    choice = choose_precision("auto", validated=bf16_valid, features="none", openvino="2026.5.0")
    assert choice.precision == "fp32" and choice.candidates == ("fp32",) and not choice.measured
    assert "cannot run it" in choice.reason and "no AMX or AVX512_BF16" in choice.reason
    choice = choose_precision("auto", validated=none_valid, features="amx", openvino="2026.5.0")
    assert choice.precision == "fp32" and "validates no reduced precision" in choice.reason
    assert not choice.measured
    # An explicit request is served where the machine can, with a note when the card did not validate it.
    choice = choose_precision("bf16", validated=none_valid, features="amx", openvino="2026.5.0")
    assert choice.precision == "bf16" and "does not record" in choice.reason
    assert choice.candidates == ("bf16",) and not choice.measured
    choice = choose_precision("bf16", validated=bf16_valid, features="amx", openvino=None)
    assert choice.precision == "fp32" and "not installed" in choice.reason
    choice = choose_precision("bf16", validated=bf16_valid, features="none", openvino="2026.5.0")
    assert choice.precision == "fp32" and "no AMX or AVX512_BF16" in choice.reason
    choice = choose_precision("int8", validated=none_valid, features="none", openvino=None)
    assert choice.precision == "int8" and "does not record" in choice.reason and not choice.measured
    assert choose_precision("fp32", validated=both, features="amx", openvino="x").precision == "fp32"
    with pytest.raises(ValueError, match="precision must be one of"):
        choose_precision("fp16", validated=both)


@pytest.mark.parametrize(
    ("validated", "features", "openvino", "want"),
    [
        # Both validated, a machine that runs both: fp32, bf16 and int8 are all timed.
        (("bf16", "int8"), "amx", "2026.5.0", ("fp32", "bf16", "int8")),
        (("bf16", "int8"), "avx512_bf16", "2026.5.0", ("fp32", "bf16", "int8")),
        # No bf16 instructions, or no OpenVINO: bf16 drops out, int8 (which runs anywhere) stays.
        (("bf16", "int8"), "none", "2026.5.0", ("fp32", "int8")),
        (("bf16", "int8"), "amx", None, ("fp32", "int8")),
        (("int8",), "none", None, ("fp32", "int8")),
        (("int8",), "amx", "2026.5.0", ("fp32", "int8")),
        (("bf16",), "avx512_bf16", "2026.5.0", ("fp32", "bf16")),
        (("bf16",), "amx", None, ("fp32",)),
        ((), "amx", "2026.5.0", ("fp32",)),
    ],
)
def test_auto_times_every_validated_precision_the_machine_runs(validated, features, openvino, want):
    checks = {"fp32": True, **dict.fromkeys(validated, True)}
    choice = choose_precision("auto", validated=checks, features=features, openvino=openvino)
    assert choice.candidates == want
    assert choice.measured == (len(want) > 1)
    # Until the candidates are timed, auto serves fp32.
    assert choice.precision == "fp32"
    assert choice.machine == f"CPU {features}, OpenVINO {openvino or 'not installed'}"
    assert choice.machine in choice.reason
    if "bf16" in validated and "bf16" not in want:
        why = "not installed" if openvino is None else "no AMX or AVX512_BF16"
        assert "bf16" in choice.note and why in choice.note and choice.note in choice.reason
    else:
        assert choice.note == ""
    # A precision the card did not validate is never a candidate.
    unvalidated = {"fp32": True, **dict.fromkeys(validated, False)}
    assert choose_precision(
        "auto", validated=unvalidated, features=features, openvino=openvino
    ).candidates == ("fp32",)


def test_the_fastest_measured_candidate_is_chosen_and_every_timing_named():
    choice = choose_precision(
        "auto",
        validated={"fp32": True, "bf16": True, "int8": True},
        features="avx512_bf16",
        openvino="2026.5.0",
    )
    fastest = fastest_choice(choice, {"fp32": 1.23e-3, "bf16": 0.61e-3, "int8": 0.48e-3})
    assert fastest.precision == "int8"
    assert fastest.reason == (
        "auto: int8, the fastest measured of fp32 1.23 ms, bf16 0.61 ms, int8 0.48 ms per step at 16 states "
        "(CPU avx512_bf16, OpenVINO 2026.5.0)"
    )
    assert fastest_choice(choice, {"fp32": 1e-3, "bf16": 2e-3, "int8": 3e-3}).precision == "fp32"
    # A tie keeps fp32; a candidate that failed to open is named with why.
    assert fastest_choice(choice, {"fp32": 1e-3, "int8": 1e-3}).precision == "fp32"
    failed = fastest_choice(choice, {"fp32": 1e-3, "int8": 0.5e-3}, {"bf16": "RuntimeError: no kernel"})
    assert failed.precision == "int8"
    assert (
        "fp32 1.00 ms, int8 0.50 ms" in failed.reason
        and "bf16 failed to open (RuntimeError: no kernel)" in (failed.reason)
    )


def test_explicit_models_are_served_in_fp32(tiny_models):
    model = load_model(tiny_models["bc"], threads=1, precision="bf16")
    assert model.precision == "fp32" and model.engine is None and "explicit" in model.precision_reason


def test_the_load_log_says_which_precision_was_chosen(tiny_models, caplog):
    with caplog.at_level(logging.INFO, logger="service.model"):
        model = load_model(tiny_models["irvs"], threads=1, precision="auto")
    assert model.precision == "fp32"  # the tiny model's card validates nothing
    assert any("precision auto: fp32" in r.getMessage() for r in caplog.records)


def _validating(src, dst, *precisions):
    """A copy of the model file `src` whose card records a passing export check for each of `precisions`."""
    proto = onnx.load(str(src))
    entry = next(e for e in proto.metadata_props if e.key == CARD_KEY)
    card = json.loads(entry.value)
    check = {
        "passed": True, "states": 8, "chains": 16, "steps": 5, "ranking_agreement": 0.99,
        "action_error_median": 0.01, "action_error_p90": 0.02, "fp32_spread_p90": 0.03,
        "min_ranking_agreement": 0.95, "max_action_error_p90": 0.03, "runtime": "test", "cpu": cpu_features(),
    }  # fmt: skip
    card["precisions"] = {p: PrecisionCheck(precision=p, **check).model_dump(mode="json") for p in precisions}
    entry.value = json.dumps(card)
    onnx.save(proto, str(dst))
    return dst


def _assert_fastest_served(model, timed):
    """auto timed exactly `timed`, serves the fastest of its recorded times, and its reason names each."""
    times = model.precision_times
    assert set(times) == set(timed), model.precision_reason
    assert all(t > 0 for t in times.values())
    assert model.precision == min(times, key=times.get), (times, model.precision_reason)
    assert model.precision_reason.startswith(f"auto: {model.precision}, the fastest measured of ")
    for precision, seconds in times.items():
        assert f"{precision} {1e3 * seconds:.2f} ms" in model.precision_reason
    assert model.engine.precision == model.precision
    if model.precision == "fp32":
        assert model.reference_engine is None
    else:
        assert model.reference_engine is not None and model.reference_engine.precision == "fp32"
    # Row tiles only for ONNX Runtime engines, at the served precision.
    if isinstance(model.engine, OrtEngine):
        assert model.tile_engine is not None and model.tile_engine.precision == model.precision
    else:
        assert model.tile_engine is None


def test_auto_serves_the_faster_of_fp32_and_a_validated_int8(tiny_models, tmp_path, caplog):
    path = _validating(tiny_models["irvs"], tmp_path / "int8.onnx", "int8")
    with caplog.at_level(logging.INFO, logger="service.model"):
        model = load_model(path, threads=2, precision="auto")
    _assert_fastest_served(model, {"fp32", "int8"})
    assert "bf16 " not in model.precision_reason.split("(CPU")[0]
    # The reason is what the load log line says.
    assert any(model.precision_reason in r.getMessage() for r in caplog.records)
    # Explicit requests are not timed.
    for precision in ("fp32", "int8"):
        explicit = load_model(path, threads=1, precision=precision)
        assert explicit.precision == precision and explicit.precision_times == {}
        assert explicit.precision_reason.startswith(f"{precision} as asked")


@pytest.mark.parametrize("algo", ["irvs", "ibc"])
def test_auto_times_bf16_and_int8_where_both_are_validated(tiny_models, tmp_path, algo):
    path = _validating(tiny_models[algo], tmp_path / f"{algo}.onnx", "bf16", "int8")
    model = load_model(path, threads=1, precision="auto")
    # bf16 competes where this machine can run it (OpenVINO and AMX or AVX512_BF16), int8 everywhere.
    _assert_fastest_served(model, {"fp32", "int8", "bf16"} if HAVE_BF16 else {"fp32", "int8"})
    if not HAVE_BF16:
        assert "the card validated bf16 but this machine cannot run it" in model.precision_reason


def test_auto_skips_a_candidate_that_fails_to_open(tiny_models, tmp_path, monkeypatch):
    import service.model

    path = _validating(tiny_models["irvs"], tmp_path / "int8.onnx", "int8")
    real = service.model.open_engine

    def no_int8(data, precision, threads, *, card=None):
        if precision == "int8":
            raise RuntimeError("cannot compile the quantised graph\nsecond line")
        return real(data, precision, threads, card=card)

    monkeypatch.setattr(service.model, "open_engine", no_int8)
    model = load_model(path, threads=1, precision="auto")
    assert model.precision == "fp32" and set(model.precision_times) == {"fp32"}
    assert "int8 failed to open (RuntimeError: cannot compile the quantised graph)" in model.precision_reason
    assert model.reference_engine is None and model.engine.precision == "fp32"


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
