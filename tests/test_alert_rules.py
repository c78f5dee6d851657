"""deploy/prometheus/alerts.yml: valid rules, and each alert fires (and only then) on series that promtool replays,
using metric names the services really expose."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

from system_tools import require_tool

PROM = Path(__file__).resolve().parents[1] / "deploy" / "prometheus"


def test_alert_rules_pass_promtool_and_their_unit_tests():
    promtool = require_tool("promtool")
    for args in (["check", "rules", "alerts.yml"], ["test", "rules", "alerts_test.yml"]):
        p = subprocess.run([promtool, *args], cwd=PROM, capture_output=True, text=True, timeout=60)
        assert p.returncode == 0, p.stdout + p.stderr


def test_alert_rules_only_use_metrics_the_services_expose():
    telemetry = (Path(__file__).resolve().parents[1] / "saavn_common" / "bus" / "telemetry.py").read_text()
    exposed = set(re.findall(r'"(saavn_[a-z_]+)"', telemetry))
    rules = "\n".join(ln for ln in (PROM / "alerts.yml").read_text().splitlines() if not ln.lstrip().startswith("#"))
    used = set(re.findall(r"\b(saavn_[a-z_]+)\b", rules))
    assert used and used <= exposed, used - exposed
