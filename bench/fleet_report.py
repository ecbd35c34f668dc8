"""The pure parts of `python -m bench.fleet`: the miss rule over a trial's robots, the search for N_max, task
success against the reference, and the tables. Nothing here starts a process or reads a clock."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from bench.common import print_table


def trial_row(groups: list[dict[str, Any]], period_s: float) -> dict[str, Any]:
    """One trial's figures from its group processes' results (`bench.fleet_group`).

    A miss is a tick whose controller applied the fallback: its answer came later than the period (the action
    deadline), failed, found every request slot busy, or ran fewer Langevin steps than the fleet asks (fewer
    than one: an answer that ran none is a miss too). The trial passes when no tick missed and no robot died."""
    robots = [robot for group in groups for robot in group["robots"]]
    crashed = [crash for group in groups for crash in group.get("crashed", [])]
    stats = [robot["stats"] for robot in robots]
    ticks = sum(s["ticks"] for s in stats)
    misses = sum(s["misses"] for s in stats)
    latencies = np.asarray([x for robot in robots for x in robot["latencies_ms"]], dtype=np.float64)
    steps = np.asarray([x for robot in robots for x in robot["steps"] if x is not None], dtype=np.float64)
    timings = np.asarray([t for robot in robots for t in robot.get("timings", [])], dtype=np.float64)
    service_cpu = [g["service_cpu_s"] for g in groups if g.get("service_cpu_s") is not None]
    own_cpu = sum(g["own_cpu_s"] for g in groups)
    return {
        "robots": len(robots),
        "ticks": ticks,
        "misses": misses,
        "late": sum(s["late_dropped"] for s in stats),
        "errors": sum(s["errors"] for s in stats),
        # Failed requests by the service's status (429: refused, its deadline too short for the queue) or type.
        "errors_by_kind": _merged([robot.get("errors", {}) for robot in robots]),
        "too_few_steps": sum(robot["too_few_steps"] for robot in robots),
        "overruns": sum(s["overruns"] for s in stats),
        "p50_ms": float(np.percentile(latencies, 50)) if latencies.size else None,
        "p99_ms": float(np.percentile(latencies, 99)) if latencies.size else None,
        "max_ms": float(latencies.max()) if latencies.size else None,
        "steps_mean": float(steps.mean()) if steps.size else None,
        "steps_min": int(steps.min()) if steps.size else None,
        # Per action answered (in time or late): a tick that found its request slots busy asked nothing.
        "answers": int(latencies.size),
        "service_cpu_ms_per_action": 1000 * sum(service_cpu) / latencies.size
        if service_cpu and latencies.size
        else None,
        # Context switches of the service's threads (each a wakeup that takes the GIL).
        "service_switches_per_action": _per_answer(
            [g.get("service_switches") for g in groups], latencies.size
        ),
        # The robots' own processes: the load generator, or (samplers in each robot's process) the sampling.
        "robot_cpu_ms_per_action": 1000 * own_cpu / latencies.size if latencies.size else None,
        # The service's own account of its answers: time queued, the sampler call, rows merged into it.
        **_service_timings(timings),
        "window_s": max((g["window_s"] for g in groups), default=0.0),
        "stopped_early": any(g.get("stopped_early") for g in groups),
        "period_ms": 1000 * period_s,
        # Robots whose thread died (their rows are missing above), with the first errors.
        "crashed": len(crashed),
        "crash_errors": sorted({crash["error"] for crash in crashed})[:3],
        "passed": ticks > 0 and misses == 0 and not crashed,
    }


def _per_answer(values: list[Any], answers: int) -> float | None:
    known = [v for v in values if v is not None]
    return sum(known) / answers if known and answers else None


def _merged(counts: list[dict[str, int]]) -> dict[str, int]:
    out: dict[str, int] = {}
    for count in counts:
        for key, value in count.items():
            out[key] = out.get(key, 0) + value
    return dict(sorted(out.items()))


def _service_timings(timings: np.ndarray) -> dict[str, float | None]:
    if not timings.size:
        return {"queue_ms_p50": None, "sampler_ms_p50": None, "rows_per_call_p50": None}
    return {
        "queue_ms_p50": float(np.percentile(timings[:, 0], 50)),
        "sampler_ms_p50": float(np.percentile(timings[:, 1], 50)),
        "rows_per_call_p50": float(np.percentile(timings[:, 2], 50)),
    }


def search_n_max(
    passes: Callable[[int], bool], *, start: int = 1, limit: int = 256, resolution: float = 0.0
) -> tuple[int, int | None]:
    """The largest N in [1, limit] for which `passes(N)`, assuming that fewer robots pass wherever more do:
    doubling from `start` to the first failure (or halving down to the first pass), then bisection until the
    gap between the largest pass and the smallest failure is at most max(1, resolution x the pass). Returns
    (largest pass, smallest failure): (0, 1) when even one robot fails, (limit, None) when the limit passes.
    Each N is tried once."""
    if limit < 1:
        raise ValueError(f"limit must be >= 1, got {limit}")
    tried: dict[int, bool] = {}

    def ok(n: int) -> bool:
        if n not in tried:
            tried[n] = passes(n)
        return tried[n]

    n = max(1, min(start, limit))
    low, high = 0, None
    if ok(n):
        low = n
        while low < limit:
            n = min(2 * low, limit)
            if not ok(n):
                high = n
                break
            low = n
    else:
        high = n
        while high > 1:
            n = high // 2
            if ok(n):
                low = n
                break
            high = n
    while high is not None and high - low > max(1, math.floor(resolution * low)):
        mid = (low + high) // 2
        if ok(mid):
            low = mid
        else:
            high = mid
    return low, high


def mean_se(values: list[float]) -> tuple[float, float]:
    """Mean and its standard error (sample standard deviation / sqrt(n); 0 for fewer than two values)."""
    arr = np.asarray(values, dtype=np.float64)
    if arr.size == 0:
        return float("nan"), float("nan")
    se = float(arr.std(ddof=1) / math.sqrt(arr.size)) if arr.size > 1 else 0.0
    return float(arr.mean()), se


def success_comparison(fleet: list[dict[str, Any]], reference: list[dict[str, Any]]) -> dict[str, Any]:
    """Tasks per episode at the operating point against the reference (one robot served cold), on the same env
    seeds: both means with their standard errors, the paired difference and its standard error. The bar: the
    fleet's mean is not below the reference's by more than one standard error of the reference."""
    fleet_tasks = [e["tasks"] for e in fleet]
    ref_tasks = [e["tasks"] for e in reference]
    fleet_mean, fleet_se = mean_se(fleet_tasks)
    ref_mean, ref_se = mean_se(ref_tasks)
    by_seed = {e["seed"]: e["tasks"] for e in reference}
    diffs = [e["tasks"] - by_seed[e["seed"]] for e in fleet if e["seed"] in by_seed]
    diff_mean, diff_se = mean_se(diffs)
    return {
        "episodes": len(fleet_tasks),
        "reference_episodes": len(ref_tasks),
        "tasks_mean": fleet_mean,
        "tasks_se": fleet_se,
        "reference_tasks_mean": ref_mean,
        "reference_tasks_se": ref_se,
        "paired_episodes": len(diffs),
        "difference_mean": diff_mean,
        "difference_se": diff_se,
        "success_rate": float(np.mean([e["success"] for e in fleet])) if fleet else None,
        "reference_success_rate": float(np.mean([e["success"] for e in reference])) if reference else None,
        "within_one_se": bool(fleet_tasks and ref_tasks and fleet_mean >= ref_mean - ref_se),
    }


def _cell(value: Any, digits: int = 1) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


TRIAL_HEADERS = [
    "contender", "N", "ticks", "misses", "late", "errors", "< min steps", "p50 ms", "p99 ms", "queue ms p50",
    "sampler ms p50", "rows/call p50", "steps/action",
    "service CPU ms/action", "service switches/action", "robot CPU ms/action", "window s", "load 1-min",
    "no miss",
]  # fmt: skip


def trial_cells(name: str, row: dict[str, Any]) -> list[str]:
    steps = "-" if row["steps_mean"] is None else f"{row['steps_mean']:.1f} [min {row['steps_min']}]"
    return [
        name, str(row["robots"]), str(row["ticks"]), str(row["misses"]), str(row["late"]), _errors(row),
        str(row["too_few_steps"]), _cell(row["p50_ms"]), _cell(row["p99_ms"]), _cell(row["queue_ms_p50"]),
        _cell(row["sampler_ms_p50"]), _cell(row["rows_per_call_p50"]), steps,
        _cell(row["service_cpu_ms_per_action"], 2), _cell(row.get("service_switches_per_action"), 1),
        _cell(row["robot_cpu_ms_per_action"], 2),
        _cell(row["window_s"]) + (" (stopped at a miss)" if row["stopped_early"] else ""),
        _cell(row.get("load_start"), 2), "yes" if row["passed"] else "no",
    ]  # fmt: skip


def _errors(row: dict[str, Any]) -> str:
    kinds = row.get("errors_by_kind") or {}
    detail = ", ".join(f"{n} x {kind}" for kind, n in kinds.items())
    return f"{row['errors']} ({detail})" if detail else str(row["errors"])


def print_trials(trials: list[tuple[str, dict[str, Any]]]) -> None:
    print_table(TRIAL_HEADERS, [trial_cells(name, row) for name, row in trials])


def print_summary(model: str, n_max: dict[str, tuple[int, int | None]], limits: dict[str, int]) -> None:
    rows = []
    for name, (low, high) in n_max.items():
        bound = f">= {low} (the limit)" if high is None else f"{low} ({high} missed)"
        rows.append([name, bound, str(limits[name])])
    print(f"\n{model}: N_max, the most robots with no miss")
    print_table(["contender", "N_max", "searched up to"], rows)


def _at(trials: list[dict[str, Any]], contender: str, n: int) -> dict[str, Any] | None:
    rows = [t for t in trials if t["contender"] == contender and t["robots"] == n]
    return rows[-1] if rows else None


def _ms(value: float | None) -> str:
    return "-" if value is None else f"{value:.1f}"


def markdown(report: dict[str, Any]) -> str:
    """The docs' tables from a run's JSON: per model each contender's N_max with its figures at that N, the
    service's N_max over the in-process samplers', and the live episodes against the reference."""
    m = report["machine"]
    lines = [
        f"`{report['command']}`",
        "",
        f"CPU flags: {' '.join(m['cpu_flags']) or 'none of amx/avx512/avx_vnni'}; {m['cores']} cores; load average "
        f"(1, 5, 15 min) {', '.join(f'{x:.2f}' for x in m['load_start'])} at the start, "
        f"{', '.join(f'{x:.2f}' for x in m['load_end'])} at the end.",
    ]  # fmt: skip
    for model in report["models"]:
        if "card_sampler" not in model:  # a model whose run was cut short: its trials only
            lines += ["", f"**{model['model']}**: the run stopped after {len(model['trials'])} trials"]
            continue
        sampler = model["card_sampler"]
        lines += ["", f"**{model['model']}** ({sampler['num_samples']} chains, card steps {sampler['steps']}, "
                      f"an answer needs {model['min_steps']}+ steps; --precision: {model['precision']})", "",
                  "| contender | N_max (first miss at) | p50 / p99 ms | steps/action | service CPU ms/action | "
                  "robot CPU ms/action | load 1-min |", "| --- | --- | --- | --- | --- | --- | --- |"]  # fmt: skip
        n_max = model.get("n_max", {})
        for name, found in n_max.items():
            low, high = found["passed"], found["failed"]
            row = _at(model["trials"], name, low) or {}
            bound = f"{low} ({high})" if high is not None else f">= {low} (the limit)"
            steps = row.get("steps_mean")
            lines.append(
                f"| {name} | {bound} | {_ms(row.get('p50_ms'))} / {_ms(row.get('p99_ms'))} | "
                f"{'-' if steps is None else f'{steps:.1f}'} | {_ms(row.get('service_cpu_ms_per_action'))} | "
                f"{_ms(row.get('robot_cpu_ms_per_action'))} | {_ms(row.get('load_start'))} |"
            )
        for service, local in (("http-cold", "ort-cold"), ("http-cold", "torch-cold"), ("http", "ort-warm")):
            if service in n_max and local in n_max and n_max[local]["passed"]:
                ratio = n_max[service]["passed"] / n_max[local]["passed"]
                lines.append(f"\n{service} N_max / {local} N_max: {ratio:.2f}")
        live = model.get("live")
        if live:
            c = live["comparison"]
            lines.append(
                f"\nLive episodes at N = {live['n']} (http, sessions): {c['tasks_mean']:.2f} ± {c['tasks_se']:.2f} "
                f"tasks per episode over {c['episodes']} episodes ({live['trial']['misses']} misses in "
                f"{live['trial']['ticks']} ticks of the whole fleet); one robot served cold at the card's settings: "
                f"{c['reference_tasks_mean']:.2f} ± {c['reference_tasks_se']:.2f} over {c['reference_episodes']} "
                f"(paired difference {c['difference_mean']:+.2f} ± {c['difference_se']:.2f}); within one SE of "
                f"the reference: {'yes' if c['within_one_se'] else 'no'}."
            )
    return "\n".join(lines)
