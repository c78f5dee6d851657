"""System tools some integration tests need (promtool/prometheus, docker-compose, ip): find, else apt-get, else skip."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess

import pytest

APT_PACKAGES = {"promtool": "prometheus", "prometheus": "prometheus", "docker-compose": "docker-compose",
                "ip": "iproute2", "amtool": "prometheus-alertmanager", "chromium": "chromium"}


def require_tool(name: str) -> str:
    """Path of ``name``; installs its Debian package once if missing and apt works, otherwise skips the test."""
    path = shutil.which(name)
    if path:
        return path
    pkg = APT_PACKAGES[name]
    if shutil.which("apt-get") and os.geteuid() == 0:
        env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
        try:
            subprocess.run(["apt-get", "install", "-y", "-qq", "--no-install-recommends", pkg], env=env,
                           capture_output=True, timeout=300, check=False)
        except (OSError, subprocess.TimeoutExpired):
            pass
        path = shutil.which(name)
        if path:
            return path
    pytest.skip(f"{name} not found and `apt-get install -y {pkg}` was not possible here")


def stop_process(proc: "subprocess.Popen | None", timeout_s: float) -> int | None:
    """SIGTERM, wait; SIGKILL if it overstays. Returns the exit code of a clean stop, None if it had to be killed."""
    if proc is None:
        return None
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        return proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(10)
        return None
