"""The speed-against-error study (placeholder until the pipeline lands)."""

from __future__ import annotations

from pathlib import Path
from typing import Any


def find_study_records(root: Path) -> list[tuple[Path, dict[str, Any]]]:
    return []


def study_html_section(record: dict[str, Any], base: Path) -> str:
    return ""
