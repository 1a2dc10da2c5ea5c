"""A text progress bar for long fits, in the style of tqdm (no dependency)."""

import sys
import time


def _clock(seconds: float) -> str:
    seconds = int(round(seconds))
    return f"{seconds // 60:02d}:{seconds % 60:02d}"


class ProgressBar:
    """`fit 42%|########          | 42/100 [00:12<00:17, 3.40 it/s, loss=1.234e-03]`.

    On a terminal the line is redrawn in place; elsewhere (a log, CI) a line is printed every
    tenth of the way, so logs stay short. Written to `file` (default: `sys.stderr`).

    **Arguments:** `total` steps, a `desc` label, the bar `width` in characters.
    """

    def __init__(self, total: int, desc: str = "fit", file=None, width: int = 20):
        self.total, self.desc, self.width = max(int(total), 1), desc, width
        self.file = sys.stderr if file is None else file
        self.start = time.perf_counter()
        self.tty = bool(getattr(self.file, "isatty", lambda: False)())
        self._last_decile = -1

    def line(self, done: int, loss: float) -> str:
        elapsed = time.perf_counter() - self.start
        rate = done / elapsed if elapsed > 0 else 0.0
        remaining = (self.total - done) / rate if rate > 0 else 0.0
        filled = int(self.width * done / self.total)
        bar = "#" * filled + " " * (self.width - filled)
        return (f"{self.desc} {100 * done // self.total:3d}%|{bar}| {done}/{self.total} "
                f"[{_clock(elapsed)}<{_clock(remaining)}, {rate:.2f} it/s, loss={loss:.3e}]")

    def update(self, done: int, loss: float) -> None:
        """Show that `done` of `total` steps are finished, the latest loss being `loss`."""
        if self.tty:
            print("\r" + self.line(done, loss), end="", file=self.file, flush=True)
            return
        decile = 10 * done // self.total
        if decile != self._last_decile or done == self.total:
            self._last_decile = decile
            print(self.line(done, loss), file=self.file, flush=True)

    def close(self) -> None:
        if self.tty:
            print(file=self.file, flush=True)
