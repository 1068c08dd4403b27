"""The benchmark's memory probe: the extra peak memory of one estimator call.

On Linux the *resident set size* high-water mark above the RSS before the call
(``/proc/self/status`` ``VmHWM - VmRSS``, reset per call through ``/proc/self/clear_refs``), which
sees OpenCV, PoseLib and torch CPU allocations alike (tracemalloc sees none of them); memory the
allocator reuses from earlier calls is not counted, so it is a lower bound. On CUDA,
``torch.cuda.max_memory_allocated`` above the allocation before the call. :attr:`PeakMemory.kind`
names which (the report prints it). Units: MiB.
"""

from __future__ import annotations

import torch

__all__ = ["PeakMemory"]


class PeakMemory:
    """Extra peak memory of one call: RSS high-water mark on Linux, CUDA allocator on GPU.

    ``start()`` before the call, ``stop()`` after it returns the extra peak in MiB (>= 0), or None
    where nothing can be measured (no ``/proc/self/clear_refs``; :attr:`kind` then says so).
    """

    def __init__(self, device: str = "cpu") -> None:
        self.cuda = device.startswith("cuda")
        self.kind = "cuda max_memory_allocated" if self.cuda else "RSS high-water mark (VmHWM - VmRSS)"
        self.available = self.cuda or self._rss_available()
        self._base = 0.0
        if not self.available:
            self.kind = "not measured (needs Linux /proc/self/clear_refs)"

    @staticmethod
    def _status() -> dict[str, float]:
        out = {}
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith(("VmHWM:", "VmRSS:")):
                    out[line.split(":")[0]] = float(line.split()[1]) / 1024.0  # kB -> MiB
        return out

    def _rss_available(self) -> bool:
        try:
            self._reset_rss()
            s = self._status()
            return "VmHWM" in s and "VmRSS" in s
        except OSError:
            return False

    @staticmethod
    def _reset_rss() -> None:
        with open("/proc/self/clear_refs", "w", encoding="ascii") as f:
            f.write("5")  # reset the peak RSS to the current RSS (Linux >= 4.0)

    def start(self) -> None:
        if not self.available:
            return
        if self.cuda:
            torch.cuda.reset_peak_memory_stats()
            self._base = torch.cuda.memory_allocated() / 2**20
        else:
            self._reset_rss()
            self._base = self._status()["VmRSS"]

    def stop(self) -> float | None:
        if not self.available:
            return None
        if self.cuda:
            return max(0.0, torch.cuda.max_memory_allocated() / 2**20 - self._base)
        return max(0.0, self._status()["VmHWM"] - self._base)
