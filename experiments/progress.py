"""A small terminal progress bar on stderr: frames done out of frames planned."""

from __future__ import annotations

import sys
import time


class ProgressBar:
    """One line ``label [#####.....] 41% 2050/5000 frames 0:42 elapsed`` on a text stream.

    On a terminal the line is redrawn in place at most every ``min_interval`` seconds; on any
    other stream (a log file, a captured pipe) a line is written at each 10% step, so logs stay
    short.

    Parameters
    ----------
    total : units of work planned (frames); must be > 0.
    label : text before the bar.
    stream : where to write (default ``sys.stderr``).
    """

    def __init__(self, total: int, label: str = "", stream=None, width: int = 30, min_interval: float = 0.2):
        if not total > 0:
            raise ValueError(f"ProgressBar total must be > 0 units of work, got {total!r}")
        self.total, self.label, self.width = int(total), label, int(width)
        self.stream = sys.stderr if stream is None else stream
        self.min_interval = float(min_interval)
        self.done = 0
        self._start = time.monotonic()
        self._last_draw = -float("inf")
        self._last_decile = -1
        self._printed_done = -1
        self._tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._closed = False

    def advance(self, n: int = 1) -> None:
        """Count ``n`` more units done (clipped to the total) and redraw if due."""
        self.done = min(self.total, self.done + int(n))
        self._draw(final=False)

    def close(self) -> None:
        """Draw the final line once (complete or not) and end it with a newline."""
        if not self._closed:
            self._closed = True
            self._draw(final=True)

    def __enter__(self) -> "ProgressBar":
        self._draw(final=False)
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def line(self) -> str:
        """The current bar as text, without line ending."""
        fraction = self.done / self.total
        filled = int(round(fraction * self.width))
        elapsed = int(time.monotonic() - self._start)
        bar = "#" * filled + "." * (self.width - filled)
        return (f"{self.label} [{bar}] {fraction:4.0%} {self.done}/{self.total} frames "
                f"{elapsed // 60}:{elapsed % 60:02d} elapsed")

    def _draw(self, final: bool) -> None:
        now = time.monotonic()
        if self._tty:
            if final or now - self._last_draw >= self.min_interval:
                self.stream.write("\r" + self.line() + ("\n" if final else ""))
                self.stream.flush()
                self._last_draw = now
            return
        decile = int(10 * self.done / self.total)
        if (final and self.done != self._printed_done) or decile > self._last_decile:
            self._last_decile, self._printed_done = decile, self.done
            self.stream.write(self.line() + "\n")
            self.stream.flush()
