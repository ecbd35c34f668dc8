"""Markdown pieces shared by the experiment docs."""

from __future__ import annotations

from collections.abc import Iterable


def claims_table(
    claims: Iterable[tuple[str, bool, str]], header: tuple[str, str, str] = ("claim", "holds", "measured")
) -> list[str]:
    """A markdown table of (statement, holds, measured) rows; a claim that fails is shown in bold."""
    lines = [f"| {header[0]} | {header[1]} | {header[2]} |", "| --- | --- | --- |"]
    for statement, holds, measured in claims:
        lines.append(f"| {statement} | {'yes' if holds else '**no**'} | {measured} |")
    return lines
