"""The container tests (marker `container`) build and run real images with podman, docker and podman-compose.
They run in `.ci/run`'s container step (IRVS_CONTAINER_TESTS=1, after `scripts/image --install-tools`); the
normal suite skips them. Their measured figures are printed at the end of the run."""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.deploy.containers import ENABLE, MEASURED, build, require

SKIPPED: list[str] = []


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if os.environ.get(ENABLE) == "1":
        return
    skip = pytest.mark.skip(reason=f"container tests run in .ci/run's container step ({ENABLE}=1)")
    for item in items:
        if "container" in item.keywords:
            item.add_marker(skip)


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    if report.skipped and "container" in report.keywords and os.environ.get(ENABLE) == "1":
        SKIPPED.append(report.nodeid)


def pytest_sessionfinish(session: pytest.Session) -> None:
    # Where the container tests are asked for, a skip is a failure: CI must not pass on tests that did not run.
    if SKIPPED:
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


def pytest_terminal_summary(terminalreporter: Any) -> None:
    if SKIPPED:
        terminalreporter.write_sep(
            "!", f"{len(SKIPPED)} container tests skipped with {ENABLE}=1: " + ", ".join(SKIPPED)
        )
    if MEASURED:
        terminalreporter.write_sep("-", "container figures")
        terminalreporter.write_line(json.dumps(MEASURED, indent=1, sort_keys=True))


@pytest.fixture(scope="session")
def podman_images(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, dict[str, Any]]]:
    """The service, router and sim images, built once per session by scripts/image with podman on the Debian
    base it makes (the wheelhouse and base come from its cache when current)."""
    require("podman")
    built = build(Path(tmp_path_factory.mktemp("podman-build")), "--engine", "podman", "--images", "all")
    for name, record in built.items():
        MEASURED[f"podman {name} image"] = {
            "build_s": round(float(record["seconds"]), 1),
            "mb": round(record["bytes"] / 1e6, 1),
            "base": record["base"],
        }
    yield built
