"""Measuring a block of work: peak resident memory (stages' reports and the benchmarks)."""
from __future__ import annotations

import threading


class PeakMemory:
    """Peak resident memory of this process while the block runs (sampled every 20 ms)."""

    def __enter__(self):
        import psutil

        self._process, self.peak, self._stop = psutil.Process(), 0, threading.Event()
        self.peak = self._process.memory_info().rss

        def sample():
            while not self._stop.wait(0.02):
                self.peak = max(self.peak, self._process.memory_info().rss)

        self._thread = threading.Thread(target=sample, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, self._process.memory_info().rss)
