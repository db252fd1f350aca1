"""Where numba keeps the compiled planning kernels, and whether this process compiled them or loaded them.

The kernels of `runtime.fused` are compiled with `cache=True`: the first process after an install (or an edit of
the source) compiles them (about 35 s on a 2-core x86 VM, minutes on a Raspberry Pi) and writes the machine code
to disk; later processes load it in about a second. numba picks the folder: `__pycache__` next to `fused.py`
when that is writable (an editable install in the user's home), else the user's cache folder
(`~/.cache/numba/...` on Linux), or `NUMBA_CACHE_DIR` when set. All are persistent and writable by the user who
runs the agent, so a non-root robot user compiles once.

`cache_report()` reads numba's per-kernel counters after `runtime.mpc.warm_up()`, so the agent can log which of
the two happened and where the cache is.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from types import ModuleType


@dataclass(frozen=True)
class CacheReport:
    """What numba did for the fused kernels in this process so far."""

    kernels: int  # fused kernels that have at least one specialization in this process
    loaded: int  # specializations loaded from the on-disk cache
    compiled: int  # specializations compiled in this process (then written to the cache when it is writable)
    folders: tuple[str, ...]  # the cache folders in use
    writable: bool  # every cache folder is writable by this process

    def describe(self, seconds: float) -> str:
        """One line for the agent's log."""
        where = ", ".join(self.folders) or "no cache folder"
        if self.compiled == 0:
            return f"planning kernels loaded from numba's cache in {seconds:.1f} s ({self.loaded} kernels, {where})"
        note = "cached for the next start" if self.writable else "NOT cached: the folder is not writable"
        return (
            f"planning kernels compiled in {seconds:.1f} s ({self.compiled} compiled, {self.loaded} loaded; "
            f"{note}: {where})"
        )


def cache_report(module: ModuleType | None = None) -> CacheReport:
    """Count cache hits and misses of every numba dispatcher in `module` (default `runtime.fused`)."""
    from numba.core.registry import CPUDispatcher

    if module is None:
        from runtime import fused as module

    kernels = loaded = compiled = 0
    folders: set[str] = set()
    for obj in vars(module).values():
        if not isinstance(obj, CPUDispatcher) or not obj.signatures:
            continue
        stats = obj.stats
        kernels += 1
        loaded += sum(stats.cache_hits.values())
        compiled += sum(stats.cache_misses.values())
        if stats.cache_path:
            folders.add(stats.cache_path)
    writable = bool(folders) and all(os.access(f, os.W_OK) for f in folders)
    return CacheReport(kernels, loaded, compiled, tuple(sorted(folders)), writable)
