"""deploy/prometheus/alerts.yml: valid rules, and each alert fires (and only then) on series that promtool replays,
using metric names the services really expose."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

from system_tools import require_tool

PROM = Path(__file__).resolve().parents[1] / "deploy" / "prometheus"
AM = PROM.parent / "alertmanager"


def test_alert_rules_pass_promtool_and_their_unit_tests():
    promtool = require_tool("promtool")
    for args in (["check", "rules", "alerts.yml"], ["test", "rules", "alerts_test.yml"]):
        p = subprocess.run([promtool, *args], cwd=PROM, capture_output=True, text=True, timeout=60)
        assert p.returncode == 0, p.stdout + p.stderr


def test_alert_rules_only_use_metrics_the_services_expose():
    from saavn_common.telemetry import SERVICE_METRICS

    exposed: set[str] = set()  # every series name the services' registries can expose (metric families as declared)
    for cls in SERVICE_METRICS.values():
        m = cls("r", "i")
        for fam in m.registry.collect():
            suffixes = {"counter": ("_total",), "histogram": ("_bucket", "_sum", "_count")}.get(fam.type, ())
            exposed |= {fam.name, *(fam.name + x for x in suffixes)}
        m.close()
    rules = "\n".join(ln for ln in (PROM / "alerts.yml").read_text().splitlines() if not ln.lstrip().startswith("#"))
    used = set(re.findall(r"\b(saavn_[a-z_]+)\b", rules))
    assert used and used <= exposed, used - exposed


def _render(tmp_path: Path, url: str) -> Path:
    out = tmp_path / f"am-{len(url)}.yml"
    env = {"PATH": "/usr/bin:/bin", "SAAVN_AM_TEMPLATE": str(AM / "alertmanager.yml"), "SAAVN_AM_RENDERED": str(out),
           "SAAVN_ALERT_WEBHOOK_URL": url}
    p = subprocess.run(["sh", str(AM / "start.sh"), "--render-only"], env=env, capture_output=True, text=True,
                       timeout=30)
    assert p.returncode == 0, p.stderr
    return out


def test_alertmanager_configs_are_valid_with_a_webhook_url_without_one_and_for_mail_and_slack(tmp_path):
    amtool = require_tool("amtool")
    hook = _render(tmp_path, "http://alert-sink:8080/hook?token=a&b|c")
    text = hook.read_text()
    assert '- url: "http://alert-sink:8080/hook?token=a&b|c"' in text   # the URL as given, & and | included
    bare = _render(tmp_path, "")
    assert "webhook_configs" not in bare.read_text()   # no URL: alerts at the API only
    for f in (hook, bare, AM / "examples" / "email-and-slack.yml"):   # and the documented e-mail / Slack one
        p = subprocess.run([amtool, "check-config", str(f)], capture_output=True, text=True, timeout=30)
        assert p.returncode == 0, p.stdout + p.stderr


def test_prometheus_sends_alerts_to_the_compose_alertmanager():
    import yaml

    cfg = yaml.safe_load((PROM / "prometheus.yml").read_text())
    [am] = cfg["alerting"]["alertmanagers"]
    assert am["static_configs"] == [{"targets": ["alertmanager:9093"]}]
    compose = yaml.safe_load((PROM.parent / "docker-compose.yml").read_text())
    assert "alertmanager" in compose["services"]
    assert "SAAVN_ALERT_WEBHOOK_URL" in compose["services"]["alertmanager"]["environment"]
