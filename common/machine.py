"""The machine a benchmark ran on (every ``sightline bench`` target reports it)."""

from __future__ import annotations


def cpu_model() -> str:
    """The CPU model name from /proc/cpuinfo (what every benchmark reports as its machine)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    import platform

    return platform.processor() or "unknown"
