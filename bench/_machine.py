"""The machine line every benchmark prints with its figures."""

from __future__ import annotations

import os
import platform
import subprocess


def machine() -> str:
    """CPU model, logical CPU count and Python version, e.g. for docs/performance.md."""
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
        model = next((ln.split(":", 1)[1].strip() for ln in out.splitlines() if ln.startswith("Model name")), "?")
    except (OSError, subprocess.CalledProcessError):
        model = platform.processor() or "?"
    return f"{model}, {os.cpu_count()} logical CPUs, Python {platform.python_version()}"
