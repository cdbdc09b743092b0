"""Where a result was measured: the machine's name and the versions of the packages that produced
it, written beside every benchmark and throughput result so that a rerun can be compared."""

from __future__ import annotations

import os
import platform
from pathlib import Path

import torch


def device_name(device: torch.device) -> str:
    """The GPU's name, or the CPU's model name and core count."""
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return f"{line.split(':', 1)[1].strip()} ({os.cpu_count()} cores)"
    except OSError:
        pass
    return platform.processor() or platform.machine() or "cpu"


def versions() -> dict[str, str]:
    """Python, torch, MuJoCo, MuJoCo-Warp, Warp and rsl-rl versions."""
    import mujoco
    import mujoco_warp
    import warp

    from importlib import metadata

    out = {"python": platform.python_version(), "torch": torch.__version__, "mujoco": mujoco.__version__,
           "mujoco_warp": getattr(mujoco_warp, "__version__", "?"), "warp": warp.__version__}
    try:
        out["rsl_rl"] = metadata.version("rsl-rl-lib")
    except metadata.PackageNotFoundError:
        out["rsl_rl"] = "?"
    return out
