"""Peak resident memory of a stretch of code on Linux, without torch (so that a process that runs only
ONNX Runtime, ``h3o.bench.ort_session``, measures itself with the same method as the PyTorch jobs).

Linux's peak-RSS counter (VmHWM) is reset to the current RSS by writing 5 to ``/proc/self/clear_refs``;
the stretch runs; its peak increase is VmHWM - VmRSS(before). Where clear_refs is not writable the
fallback is the ``ru_maxrss`` increase, exact only in a fresh process whose RSS has not yet fallen below
an earlier peak.
"""

from __future__ import annotations

import ctypes
import re
import resource
from pathlib import Path


def release_cpu_heap() -> bool:
    """Make RSS follow live buffers from here on: glibc keeps freed chunks below its (dynamic) mmap
    threshold resident and reuses them, which would hide a run's peak. Fix the threshold at 64 KiB
    (larger blocks are mmapped and unmapped on free) and trim what is free now. False if not glibc."""
    try:
        libc = ctypes.CDLL("libc.so.6")
        M_MMAP_THRESHOLD = -3
        libc.mallopt(M_MMAP_THRESHOLD, 64 * 1024)
        libc.malloc_trim(0)
        return True
    except (OSError, AttributeError):
        return False


def trim_cpu_heap() -> bool:
    """Return the heap's free memory to the system now (glibc ``malloc_trim``); False if not glibc."""
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
        return True
    except (OSError, AttributeError):
        return False


def proc_status_kib(key: str) -> int:
    """A ``kB`` field of ``/proc/self/status`` (VmRSS, VmHWM, ...); OSError if absent."""
    m = re.search(rf"^{key}:\s+(\d+)\s+kB", Path("/proc/self/status").read_text(), re.M)
    if m is None:
        raise OSError(f"/proc/self/status has no {key}")
    return int(m.group(1))


class PeakRSS:
    """``with PeakRSS() as pm: run()`` -> ``pm.peak_bytes`` (the peak RSS increase over the RSS at
    entry) and ``pm.method`` (which counter measured it)."""

    def __init__(self):
        self.peak_bytes = 0
        self.method = ""

    def __enter__(self):
        try:
            Path("/proc/self/clear_refs").write_text("5")
            self._base = proc_status_kib("VmRSS") * 1024
            self.method = "peak RSS increase (VmHWM reset via /proc/self/clear_refs, fresh process)"
        except OSError:
            self._base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
            self.method = "ru_maxrss increase (fresh process, first run)"
        return self

    def __exit__(self, *exc):
        if self.method.startswith("peak RSS"):
            self.peak_bytes = int(proc_status_kib("VmHWM") * 1024 - self._base)
        else:
            self.peak_bytes = int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 - self._base)
        return False
