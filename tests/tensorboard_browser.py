"""TensorBoard served on loopback and looked at by headless Chromium (the `browser` test, and the screenshot in
docs/figures/): ``serve(logdir)`` starts ``tensorboard`` on a free port, ``shoot(...)`` renders its page.

    python tests/tensorboard_browser.py RUN_DIR OUT.png     # the screenshot of one run (docs/monitoring.md)
"""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys
import time
import urllib.parse
import urllib.request
from pathlib import Path
from typing import Iterator

from saavn_common.bus.session import free_port

# the legacy Scalars dashboard draws SVG (the Time Series one needs WebGL, blank in a GPU-less headless browser);
# the filter keeps to 9 training tags (one page of cards: the dashboard paginates past 12), smoothing off so the
# plotted points are the written ones
TAGS = r"^(train/(spl|success_rate|r_mean)|(policy_loss|entropy|approx_kl)/agent|entropy/cat|optim/lr|perf/steps_per_s)$"
SCALARS = f"#scalars&tagFilter={urllib.parse.quote(TAGS, safe='')}&_smoothingWeight=0"


@contextlib.contextmanager
def serve(logdir: Path, timeout_s: float = 60.0) -> Iterator[str]:
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "tensorboard.main", "--logdir", str(logdir), "--host",
                             "127.0.0.1", "--port", str(port), "--reload_interval", "1"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    base = f"http://127.0.0.1:{port}"
    try:
        end = time.monotonic() + timeout_s
        while True:
            try:
                with urllib.request.urlopen(f"{base}/data/plugin/scalars/tags", timeout=5) as r:
                    if json.loads(r.read()):
                        break
            except OSError:
                pass
            if proc.poll() is not None or time.monotonic() > end:
                raise AssertionError("tensorboard did not serve the run:\n" + (proc.stdout.read() if proc.poll()
                                                                                is not None else "(timeout)"))
            time.sleep(0.5)
        yield base
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def shoot(chrome: str, url: str, png: Path, tags: tuple[str, ...]) -> dict[str, bool]:
    """Open ``url`` in headless Chromium (Debian's, driven by Playwright: its own browser download is not
    needed), wait until each of ``tags`` is rendered (Playwright's text locators see into TensorBoard's shadow DOM),
    screenshot into ``png``; returns {tag: visible}."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        # root in CI: no user-namespace sandbox; no GPU; /dev/shm may be tiny in containers
        browser = p.chromium.launch(executable_path=chrome,
                                    args=["--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage"])
        try:
            page = browser.new_page(viewport={"width": 1500, "height": 1400})
            page.goto(url)
            seen = {}
            for tag in tags:
                loc = page.get_by_text(tag, exact=True).first
                loc.wait_for(timeout=60_000)
                seen[tag] = loc.is_visible()
            page.wait_for_timeout(1500)  # the charts' transitions settle
            page.screenshot(path=str(png))
            return seen
        finally:
            browser.close()


if __name__ == "__main__":
    import shutil

    with serve(Path(sys.argv[1]) / "tensorboard") as base:
        print(shoot(shutil.which("chromium") or "chromium", f"{base}/{SCALARS}", Path(sys.argv[2]),
                    ("train/spl", "policy_loss/agent")))
