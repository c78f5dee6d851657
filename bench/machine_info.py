"""One line describing the machine a benchmark ran on (benchmarks print it next to their numbers)."""

from __future__ import annotations

import os
import platform


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def describe() -> str:
    load = " ".join(f"{x:.2f}" for x in os.getloadavg()) if hasattr(os, "getloadavg") else "n/a"
    return (f"{platform.node()} | {platform.platform()} | {cpu_model()} | {os.cpu_count()} logical CPUs | "
            f"python {platform.python_version()} | load {load}")
