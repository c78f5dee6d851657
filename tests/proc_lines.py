"""Follow a subprocess's output line by line from a thread, and wait for a line with a given prefix."""

from __future__ import annotations

import subprocess
import threading
import time


class Lines:
    def __init__(self, proc: subprocess.Popen) -> None:
        self.proc = proc
        self.lines: list[str] = []
        self._cv = threading.Condition()
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self) -> None:
        for line in self.proc.stdout:
            with self._cv:
                self.lines.append(line.rstrip("\n"))
                self._cv.notify_all()
        with self._cv:
            self._cv.notify_all()

    def wait_for(self, needle: str, timeout_s: float) -> str:
        """The first line containing ``needle``; AssertionError with the output so far on timeout or exit."""
        end = time.monotonic() + timeout_s
        with self._cv:
            while True:
                for line in self.lines:
                    if needle in line:
                        return line
                left = end - time.monotonic()
                if left <= 0 or (self.proc.poll() is not None and not self._cv.wait(0.2)):
                    raise AssertionError(f"no line with {needle!r} after {timeout_s}s (rc={self.proc.poll()}):\n"
                                         + "\n".join(self.lines[-40:]))
                self._cv.wait(min(left, 0.2))

    def matching(self, prefix: str) -> list[str]:
        with self._cv:
            return [ln for ln in self.lines if ln.startswith(prefix)]
