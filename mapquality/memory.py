"""How much memory this process can still take, for the steps that decide to work one step
after the other, in tiles, or not at all rather than be killed (Linux's ``MemAvailable``, a
container's control-group limit, or a budget given in :data:`MEMORY_ENV`)."""

from __future__ import annotations

import os

from mapquality.errors import ConfigError

#: Memory :func:`mapquality.pipeline.prepare` adds to a loaded map, bytes per point, with its steps overlapped and one
#: after the other: ``bench/memory.py`` prints 482 / 291 on a 1.3M-point paper map and 384 / 267
#: on a 5M-point large one (rounded up from the larger).
OVERLAPPED_BYTES_PER_POINT = 500
SERIAL_BYTES_PER_POINT = 300


#: Environment variable: a memory budget in bytes (``4e9``) that :func:`available_memory_bytes`
#: never exceeds, for a machine shared with other work.
MEMORY_ENV = "MAPQUALITY_MEMORY_BYTES"


def available_memory_bytes() -> int | None:
    """Memory this process can still take: the kernel's ``MemAvailable``, capped by the control
    group's limit less its use (a container's) and by :data:`MEMORY_ENV`; None where none of
    them can be read (not Linux, no budget given)."""
    budget: int | None = None
    text = os.environ.get(MEMORY_ENV, "").strip()
    if text:
        try:
            budget = int(float(text))
        except ValueError:
            raise ConfigError(f"{MEMORY_ENV} must be a number of bytes (4e9), found {text!r}") from None
    avail = _system_memory_bytes()
    if budget is not None:
        avail = budget if avail is None else min(avail, budget)
    return avail


def _system_memory_bytes() -> int | None:
    avail: int | None = None
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    avail = int(line.split()[1]) * 1024
                    break
    except (OSError, ValueError, IndexError):
        return None
    try:
        with open("/sys/fs/cgroup/memory.max", encoding="ascii") as f:
            limit = f.read().strip()
        with open("/sys/fs/cgroup/memory.current", encoding="ascii") as f:
            used = int(f.read().strip())
        if limit != "max" and avail is not None:
            avail = min(avail, int(limit) - used)
    except (OSError, ValueError):
        pass
    return avail


def format_bytes(n: float) -> str:
    """A size for a message: GB from a tenth of one, else MB (binary units, as ``free`` shows)."""
    return f"{n / 1024.0**3:.1f} GB" if n >= 0.1 * 1024.0**3 else f"{n / 1024.0**2:.2g} MB"
