"""What machine a run was measured on, recorded beside its wall times and latencies.

The project's 2-core development machines have differed between days (an AMD EPYC and
an Intel Xeon ran the same training step 2x apart), so a time means little without it.
"""

from __future__ import annotations

import os
import platform
from pathlib import Path

import torch


def processor_name() -> str:
    """The CPU's model name (``/proc/cpuinfo``), else what ``platform`` knows, else ''."""
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        for line in cpuinfo.read_text(errors="replace").splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name" and value.strip():
                return value.strip()
    return platform.processor() or platform.machine()


def describe_machine() -> dict[str, object]:
    """Host, CPU model and count, torch version and threads, GPU name when one is used."""
    info: dict[str, object] = {
        "host": platform.node(), "cpu": processor_name(), "cpu_count": os.cpu_count(),
        "torch": torch.__version__, "threads": torch.get_num_threads(),
    }  # fmt: skip
    if torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name(0)
    return info
