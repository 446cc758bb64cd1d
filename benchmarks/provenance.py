"""What a benchmark's stored output says about where it ran: the commit and the machine."""

import os
import platform
import subprocess
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def describe() -> str:
    """``commit <hash> [(with local changes)]; <machine>, <cores> cores, the load average, Python, numpy``."""
    try:
        commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                                text=True).stdout.strip() or "?"
        dirty = subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True).stdout.strip()
    except OSError:
        commit, dirty = "?", ""
    try:
        load = "load average %.1f %.1f %.1f (1, 5, 15 min) at the start" % os.getloadavg()
    except OSError:  # pragma: no cover - not available
        load = "load average unknown"
    return (f"commit {commit}{' (with local changes)' if dirty else ''}; {platform.machine()}, "
            f"{os.cpu_count()} cores, {load}, Python {platform.python_version()}, numpy {np.__version__}")
