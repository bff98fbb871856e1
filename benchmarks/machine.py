"""What every benchmark's report says about the machine it ran on: the CPU model and the load
average (the machine may be shared, so a figure is read with the load it ran under).

The scripts run as `python benchmarks/NAME.py`, so this folder is on their path: `from machine
import cpu_model, load_average`.
"""

from __future__ import annotations

import os
import platform
from pathlib import Path


def cpu_model() -> str:
    """The CPU's model name (Linux's /proc/cpuinfo), else what `platform` knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def load_average() -> str:
    """The 1, 5 and 15 minute load averages, "a / b / c"."""
    return " / ".join(f"{x:.2f}" for x in os.getloadavg())
