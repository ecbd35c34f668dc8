"""The `trainer` command line: shared list convention, exit codes, one-line errors vs -v tracebacks, --force,
the defaults in --help, the thread default, the learning summary and progress lines for logs."""

import io
import json

import pytest

from clients.console import LineProgress, progress
from trainer.cli import EXIT_INTERNAL, EXIT_USAGE, build_parser, main
from trainer.threads import default_threads

TINY = {
    "network": {"width": 32, "depth": 2},
    "optim": {"batch_size": 64, "steps": 20, "lr": 3e-3},
    "ebm": {"num_counter_examples": 4, "train_sampler": {"steps": 5}},
    "rvs": {"width": 32, "depth": 1, "num_atoms": 21},
    "inference": {"steps": 5, "num_samples": 8},
    "data": {"validation_fraction": 0.2},
    "log_every": 10,
}


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    from trainer.datagen.didactic import generate_didactic

    return str(generate_didactic(str(tmp_path_factory.mktemp("data")), episodes=60, progress=False))


@pytest.fixture
def tiny(tmp_path):
    path = tmp_path / "tiny.json"
    path.write_text(json.dumps(TINY))
    return str(path)


def test_lists_take_spaces_or_commas_and_are_checked_when_parsed(capsys):
    parser = build_parser()
    spaced = parser.parse_args(["reproduce", "robotic", "--seeds", "0", "1", "--algos", "irvs", "bc"])
    commas = parser.parse_args(["reproduce", "robotic", "--seeds", "0,1", "--algos", "irvs,bc"])
    assert spaced.seeds == commas.seeds == (0, 1) and spaced.algos == commas.algos == ("irvs", "bc")
    nav = parser.parse_args(["reproduce", "navigation", "--seeds", "0,1,2", "--experiments", "dim", "radius"])
    assert nav.seeds == (0, 1, 2) and nav.experiments == ("dim", "radius")
    with pytest.raises(SystemExit) as exc:
        parser.parse_args(["reproduce", "robotic", "--algos", "irvs,nope"])
    assert exc.value.code == EXIT_USAGE
    assert "unknown value 'nope'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        parser.parse_args(["reproduce", "navigation", "--seeds", "a"])
    # datagen leftmost counts episodes like every generator; --size is the old name.
    assert parser.parse_args(["datagen", "leftmost", "--out", "x", "--episodes", "7"]).episodes == 7
    assert parser.parse_args(["datagen", "leftmost", "--out", "x", "--size", "7"]).episodes == 7
    assert parser.parse_args(["datagen", "leftmost", "--out", "x"]).episodes == 100_000


def test_verbose_before_or_after_the_subcommand():
    parser = build_parser()
    assert parser.parse_args(["-v", "eval", "run"]).verbose
    assert parser.parse_args(["eval", "run", "-v"]).verbose
    assert not getattr(parser.parse_args(["eval", "run"]), "verbose", False)


def test_help_shows_exit_codes_presets_and_the_thread_rule(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    top = capsys.readouterr().out
    assert "exit codes:" in top and "130" in top
    with pytest.raises(SystemExit):
        main(["fit", "--help"])
    text = capsys.readouterr().out
    assert "network.width" in text and "optim.steps" in text and "paper" in text
    assert "100000" in text  # the paper preset's step count
    assert "one torch thread per 256 units of network width" in text


def test_errors_are_one_line_and_minus_v_shows_the_traceback(tmp_path, capsys):
    argv = ["fit", "--algo", "irvs", "--dataset", str(tmp_path / "none.hdf5"), "--out", str(tmp_path / "r")]
    assert main(argv) == EXIT_USAGE
    err = capsys.readouterr().err
    assert "does not exist" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert main([*argv, "-v"]) == EXIT_USAGE
    assert "Traceback" in capsys.readouterr().err


def test_an_unexpected_error_is_not_reported_as_bad_input(tmp_path, capsys, monkeypatch):
    import trainer.fit

    def broken(*args, **kwargs):
        raise KeyError("network")

    monkeypatch.setattr(trainer.fit, "fit", broken)
    argv = ["fit", "--algo", "bc", "--dataset", "d", "--out", str(tmp_path / "r")]
    assert main(argv) == EXIT_INTERNAL
    err = capsys.readouterr().err
    assert "unexpected error: KeyError" in err and "-v" in err and "Traceback" not in err
    assert main(["-v", *argv]) == EXIT_INTERNAL
    assert "Traceback" in capsys.readouterr().err


def test_fit_refuses_an_earlier_run_unless_force_and_summarises(data, tiny, tmp_path, capsys):
    out = tmp_path / "run"
    argv = ["fit", "--algo", "irvs", "--dataset", data, "--out", str(out), "--config", tiny, "--quiet"]
    assert main(argv) == 0
    out_text, err = capsys.readouterr()
    assert "1 torch thread" in err  # width 32: the default is one thread, stated in the log
    assert (out_text + err).count("trained irvs for 20 steps") == 1  # one line per event
    assert "check on" in out_text and "held-out states" in out_text and "learning curve:" in out_text
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert rows[0]["step"] == 0 and "check_accuracy" in rows[0] and "check_accuracy" in rows[-1]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["steps"] == 20 and summary["check_heldout"] and summary["learned"] in (True, False)
    assert (out / "learning-curve.png").stat().st_size > 1000

    assert main(argv) == EXIT_USAGE
    assert "--force" in capsys.readouterr().err
    (out / "notes.txt").write_text("mine")
    assert main([*argv, "--force", "--steps", "10"]) == 0
    assert json.loads((out / "summary.json").read_text())["steps"] == 10
    assert (out / "notes.txt").read_text() == "mine"  # --force removes run files only
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert rows[-1]["step"] == 10


def test_explicit_models_are_checked_against_the_mean_action(data, tiny, tmp_path, capsys):
    out = tmp_path / "bc"
    assert (
        main(["fit", "--algo", "bc", "--dataset", data, "--out", str(out), "--config", tiny, "--quiet"]) == 0
    )
    summary = json.loads((out / "summary.json").read_text())
    assert "check_loss" in summary["check_last"] and summary["mean_action_error"] > 0
    assert "mean action" in capsys.readouterr().out


def test_default_threads_follow_width_and_cores():
    assert default_threads(32, 2) == default_threads(256, 16) == 1
    assert default_threads(512, 16) == 2 and default_threads(512, 1) == 1
    assert default_threads(2048, 4) == 4
    assert default_threads(256) >= 1  # this machine's usable CPUs


def test_progress_off_a_terminal_is_whole_lines():
    out = io.StringIO()
    bar = progress(total=50, desc="fit x", unit="step", file=out)
    assert isinstance(bar, LineProgress)
    bar.seconds = 0.0  # a line on every update
    for _ in range(3):
        bar.update(1)
    bar.set_postfix(loss="1.0")
    bar.close()
    bar.close()
    lines = out.getvalue().splitlines()
    assert "\r" not in out.getvalue() and len(lines) == 4
    assert lines[0].startswith("fit x: 1/50 step") and lines[-1].startswith("fit x: 3/50 step")
    assert "loss=1.0" in lines[-1]
    quiet = io.StringIO()
    with progress(range(4), desc="q", file=quiet) as items:
        assert list(items) == [0, 1, 2, 3]
    assert len(quiet.getvalue().splitlines()) == 1  # only the closing line within the default interval


@pytest.mark.parametrize("verbose", [False, True])
def test_third_party_notices_and_warnings_only_with_verbose(verbose):
    import subprocess
    import sys

    code = (
        "import warnings\n"
        "from clients.console import setup_output\n"
        f"setup_output({verbose})\n"
        "import gymnasium_robotics\n"  # prints a notice on import in some versions
        "from gymnasium import logger\n"
        "logger.warn('the env checker')\n"  # how gymnasium's passive env checker warns
        "warnings.warn('a library warning', DeprecationWarning)\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    if verbose:
        assert "the env checker" in done.stderr
    else:
        assert done.stderr == ""


def test_an_unknown_ablation_set_is_a_usage_error(capsys):
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args(["reproduce", "robotic", "--ablation", "--ablation-set", "nope"])
    assert exc.value.code == EXIT_USAGE
    assert (
        "invalid choice: 'nope' (choose from 'shared', 'pointmaze-medium', 'activation')"
        in capsys.readouterr().err
    )
