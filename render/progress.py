"""Progress of a rendering run: frames done, frames/s and ETA, on a terminal or as plain lines."""
from __future__ import annotations

import sys
import time


class Progress:
    """Frames done, frames/s and ETA: a tqdm bar on a terminal, plain periodic lines otherwise; `summary()` at the end.

    Frames found already done (`skip`) count towards the total but not towards the rate, so the ETA of a resumed run
    is not fooled by them.
    """

    def __init__(self, total: int, desc: str, enabled: bool = True, every_s: float = 10.0):
        self.total, self.n, self.skipped, self.t0, self.last = total, 0, 0, time.time(), 0.0
        self.enabled, self.every_s, self.desc = enabled, every_s, desc
        self.bar = None
        if enabled and sys.stderr.isatty():
            from tqdm import tqdm
            self.bar = tqdm(total=total, desc=desc, unit="frame", smoothing=0.1)

    @property
    def done(self) -> int:
        return self.n + self.skipped

    def rate(self) -> float:
        """Frames rendered now per second of wall time."""
        return self.n / max(time.time() - self.t0, 1e-9)

    def skip(self, k: int = 1):
        """k frames were already done (a resumed run)."""
        self.skipped += k
        if self.bar is not None:
            self.bar.update(k)
        self._line()

    def update(self, k: int = 1):
        """k frames were rendered now."""
        self.n += k
        if self.bar is not None:
            self.bar.update(k)
        self._line()

    def _line(self):
        if self.bar is not None or not self.enabled:
            return
        now = time.time()
        if now - self.last > self.every_s or self.done >= self.total:
            rate = self.rate()
            eta = (self.total - self.done) / rate if rate > 0 else float("inf")
            print(f"[{self.desc}] {self.done}/{self.total} frames ({self.skipped} already done), "
                  f"{rate:.2f} frames/s, {rate * 60:.1f} frames/min, ETA {eta:.0f} s", file=sys.stderr, flush=True)
            self.last = now

    def stats(self) -> dict:
        wall = time.time() - self.t0
        return {"frames_rendered": self.n, "frames_skipped": self.skipped, "wall_s": round(wall, 3),
                "frames_per_min": round(60 * self.n / max(wall, 1e-9), 2)}

    def summary(self) -> str:
        s = self.stats()
        return (f"[{self.desc}] rendered {s['frames_rendered']} frames now, skipped {s['frames_skipped']} already done, "
                f"wall {s['wall_s']:.1f} s, {s['frames_per_min']:.1f} frames/min")

    def close(self):
        if self.bar is not None:
            self.bar.close()
            self.bar = None
