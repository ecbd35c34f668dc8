"""The benchmark commands of docs/benchmarks.md run end to end on tiny sizes and write the JSON the doc quotes
(the figures themselves come from full runs on a quiet machine, not from here)."""

from __future__ import annotations

import json
from pathlib import Path

from bench import http as bench_http
from bench import sampler as bench_sampler


def test_sampler_benchmark_writes_every_size(tmp_path: Path) -> None:
    out = tmp_path / "sampler.json"
    argv = ["--width", "32", "--depth", "2", "--steps", "3", "--sizes", "1x4,3x8", "--repeats", "1", "--min-seconds", "0.2",
            "--threads", "1", "--gemm", "256x256x256", "--json", str(out)]  # fmt: skip
    assert bench_sampler.main(argv) == 0
    report = json.loads(out.read_text())
    assert [r["size"] for r in report["results"]] == ["1x4", "3x8"]
    for row in report["results"]:
        assert row["torch_eager_s"] > 0 and row["service_s"] > 0 and row["speedup"] > 0
    assert report["roofline_gflops"] > 0 and report["flops_per_chain_step"] > 0
    assert report["gemm_shape"] == [256, 256, 256]


def test_http_benchmark_measures_both_modes_and_zenoh(tmp_path: Path) -> None:
    out = tmp_path / "http.json"
    argv = ["--width", "16", "--depth", "2", "--steps", "2", "--num-samples", "4", "--threads", "1",
            "--concurrency", "1,3", "--requests", "12", "--rounds", "1", "--json", str(out)]  # fmt: skip
    assert bench_http.main(argv) == 0
    report = json.loads(out.read_text())
    rows = {(r["transport"], r["batching"], r["concurrency"]): r for r in report["results"]}
    assert set(rows) == {
        (transport, mode, c)
        for transport, mode in (("http", "on"), ("http", "off"), ("zenoh-query", "on"))
        for c in (1, 3)
    }
    for row in rows.values():
        assert row["requests"] >= 12 and row["requests_per_s"] > 0 and row["batch_rows_p50"] >= 1
    assert rows[("http", "off", 3)]["batch_rows_p50"] == 1  # batching off never merges
    assert report["merge_gain_ceiling"] > 0
    assert set(report["targets"]) >= {
        "batching_speedup_at_max_concurrency",
        "overhead_p50_at_concurrency_1_ms",
    }


def test_tiles_benchmark_compares_tiles_with_one_call(tmp_path: Path) -> None:
    from bench import tiles as bench_tiles

    out = tmp_path / "tiles.json"
    argv = ["--width", "32", "--depth", "2", "--steps", "2", "--sizes", "1x8,4x16", "--min-rows", "32",
            "--threads", "2", "--rounds", "1", "--json", str(out)]  # fmt: skip
    assert bench_tiles.main(argv) == 0
    report = json.loads(out.read_text())
    assert [(r["size"], r["tiled"]) for r in report["results"]] == [("1x8", False), ("4x16", True)]
    assert all(r["speedup"] > 0 for r in report["results"])


def test_precision_benchmark_runs_every_precision_side_by_side(tmp_path: Path) -> None:
    from bench import precision as bench_precision

    out = tmp_path / "precision.json"
    argv = ["--width", "32", "--depth", "2", "--steps", "3", "--sizes", "1x8,4x8", "--repeats", "1",
            "--min-seconds", "0.1", "--threads", "1", "--json", str(out)]  # fmt: skip
    assert bench_precision.main(argv) == 0
    report = json.loads(out.read_text())
    assert [r["size"] for r in report["results"]] == ["1x8", "4x8"]
    for row in report["results"]:
        assert set(row["actions_per_s"]) == {"fp32", "bf16", "int8"} and row["ratio_to_fp32"]["fp32"] == 1.0
    assert set(report["served"]) == {"fp32", "bf16", "int8"} and "cpu_flags" in report["machine"]


def test_quality_benchmark_rolls_out_every_precision(tiny_models, tmp_path: Path) -> None:
    from bench import quality as bench_quality

    out = tmp_path / "quality.json"
    argv = ["--model", str(tiny_models["irvs"]), "--precisions", "fp32,int8", "--steps", "2,4", "--chains", "4",
            "--episodes", "3", "--threads", "1", "--rate-rounds", "1", "--json", str(out)]  # fmt: skip
    assert bench_quality.main(argv) == 0
    report = json.loads(out.read_text())
    cells = {(r["precision"], r["steps"], r["chains"]) for r in report["results"]}
    assert cells == {(p, s, 4) for p in ("fp32", "int8") for s in (2, 4)}
    for row in report["results"]:
        assert 0.0 <= row["success"] <= 1.0 and row["actions_per_s"] > 0 and "rate_ratio_to_fp32" in row


def test_gpu_check_without_a_gpu_says_so_and_exits_0(tmp_path: Path) -> None:
    import subprocess
    import sys

    import onnxruntime
    import pytest
    import torch

    if torch.cuda.is_available() or "CUDAExecutionProvider" in onnxruntime.get_available_providers():
        pytest.skip("this machine has a GPU path: the check would measure it")
    out = tmp_path / "gpu.json"
    done = subprocess.run(
        [sys.executable, "-m", "bench.gpu", "--json", str(out)], capture_output=True, text=True, timeout=600
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.splitlines()[0].startswith("no GPU here: torch ")
    report = json.loads(out.read_text())
    assert report["gpu"] is None and report["training"] == [] and report["serving"] == []
    assert report["reason"] == done.stdout.splitlines()[0]
    assert report["found"]["onnxruntime_cuda"] is False and report["command"].endswith(str(out))


def test_fit_speed_benchmark_times_each_algorithm(tmp_path: Path) -> None:
    from bench import fit_speed as bench_fit_speed

    out = tmp_path / "fit_speed.json"
    argv = ["--algos", "irvs,bc", "--steps", "2", "--warmup", "0", "--repeats", "2", "--episodes", "20",
            "--json", str(out)]  # fmt: skip
    assert bench_fit_speed.main(argv) == 0
    report = json.loads(out.read_text())
    assert [r["algo"] for r in report["results"]] == ["irvs", "bc"]
    for row in report["results"]:
        assert len(row["cpu_s_per_step_all"]) == 2 and row["cpu_s_per_step"] > 0 and row["steps_per_s"] > 0
    assert "vector_flags" in report["machine"] and "load_average" in report


def test_deadline_benchmark_answers_every_request_and_counts_steps(tmp_path: Path) -> None:
    from bench import deadline as bench_deadline

    out = tmp_path / "deadline.json"
    argv = ["--width", "16", "--depth", "2", "--steps", "50", "--num-samples", "4", "--threads", "1",
            "--deadlines", "200,1000", "--concurrency", "3", "--requests", "12", "--json", str(out)]  # fmt: skip
    assert bench_deadline.main(argv) == 0
    report = json.loads(out.read_text())
    assert [r["deadline_ms"] for r in report["results"]] == [200.0, 1000.0]
    for row in report["results"]:
        # Every request is accounted for: answered (with the steps its call ran) or lost, by status.
        assert row["requests"] == 12 and row["answered"] + row["lost"] == 12
        assert row["lost"] == sum(row["lost_by_status"].values())
        if row["answered"]:
            assert 0 <= row["steps_min"] <= row["steps_p50"] <= row["steps_max"] <= 50
            assert row["p50_ms"] <= row["p99_ms"] <= row["max_ms"]
        # The service's CPU per request: its event loop is part of the whole process.
        assert 0 <= row["loop_cpu_ms_per_request"] <= row["service_cpu_ms_per_request"]
        assert row["steal_percent"] is None or 0 <= row["steal_percent"] <= 100
    assert report["concurrency"] == 3 and report["slack_ms"] == 5.0
    assert "cpu_flags" in report["machine"] and len(report["machine"]["load_start"]) == 3


def test_repository_benchmark_swaps_and_compares_one_model_with_two(tmp_path: Path) -> None:
    from bench import repository as bench_repository

    out = tmp_path / "repository.json"
    argv = ["--width", "16", "--depth", "2", "--steps", "2", "--num-samples", "4", "--threads", "1",
            "--clients", "4", "--swaps", "1", "--gap-s", "1", "--poll-s", "0.2", "--requests", "40",
            "--rounds", "1", "--json", str(out)]  # fmt: skip
    assert bench_repository.main(argv) == 0
    report = json.loads(out.read_text())
    swaps = report["swaps"]
    assert (
        len(swaps["swap_s"]) == 1
        and swaps["versions_seen"] == [1, 2]
        and swaps["statuses"] == {"200": swaps["answers"]}
    )
    rows = report["throughput"]["rows"]
    assert [r["models"] for r in rows] == [1, 2] and all(r["requests_per_s"] > 0 for r in rows)
    assert report["throughput"]["ratio"] > 0 and report["load_average_before"]
