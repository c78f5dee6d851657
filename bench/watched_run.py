"""One long Matterport3D-scale run, watched the way a week-long run is (issue 24): ``saavn up`` on a lazy mp3d-like
tree, scraped by a real Prometheus (file-based discovery from ``RUN_DIR/prometheus_targets.json``) that evaluates
``deploy/prometheus/alerts.yml`` and sends to a real Alertmanager (``deploy/alertmanager``), whose webhook posts to a
receiver in this script. Half-way, the learner hangs (SIGSTOP) past ``SaavnLearnerDown``'s ``for:`` and is then
killed (SIGKILL): ``saavn up`` restarts it with ``--resume``. At the end every dashboard query (the ``run`` variable
set) is read over the whole run with ``query_range``.

    .venv/bin/python bench/watched_run.py --data-root data/mp3d-like --minutes 60 --out runs/watched \\
        --report docs/results/watched

Writes to ``--report``: ``summary.json`` (alert timeline, dashboard coverage, disk growth, training progress),
``samples.jsonl`` (one row a minute), ``watched_run.png``/``.pdf`` (bench/watched_report.py draws them).
Needs ``prometheus`` and ``prometheus-alertmanager`` on PATH (Debian packages of the same names).
"""

from __future__ import annotations

import argparse
import http.server
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.parse
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
sys.path.insert(0, str(ROOT / "deploy" / "grafana"))
from machine_info import describe  # noqa: E402
import make_dashboard  # noqa: E402

ALERT = "SaavnLearnerDown"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def get_json(url: str, timeout: float = 5.0):
    with urllib.request.urlopen(url, timeout=timeout) as r:
        return json.loads(r.read())


class WebhookSink:
    """Alertmanager's webhook receiver: every POSTed notification, with the time it came, in memory and a file."""

    def __init__(self, path: Path) -> None:
        self.path, self.messages, self.lock = path, [], threading.Lock()
        sink = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def do_POST(self) -> None:
                body = json.loads(self.rfile.read(int(self.headers.get("Content-Length", 0))))
                row = {"received": time.time(), "message": body}
                with sink.lock:
                    sink.messages.append(row)
                    with sink.path.open("a") as fh:
                        fh.write(json.dumps(row) + "\n")
                self.send_response(200)
                self.end_headers()

            def log_message(self, *a) -> None:
                pass

        self.server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server.server_port}/saavn-alerts"
        threading.Thread(target=self.server.serve_forever, daemon=True).start()

    def first(self, status: str, alertname: str, after: float = 0.0) -> dict | None:
        with self.lock:
            return next((m for m in self.messages if m["received"] >= after and m["message"]["status"] == status
                         and any(a["labels"]["alertname"] == alertname for a in m["message"]["alerts"])), None)


def start_alertmanager(work: Path, port: int, webhook: str) -> subprocess.Popen:
    """The compose stack's Alertmanager config, rendered by its own start.sh, on the Debian binary."""
    rendered = work / "alertmanager.yml"
    env = dict(os.environ, SAAVN_AM_TEMPLATE=str(ROOT / "deploy/alertmanager/alertmanager.yml"),
               SAAVN_AM_RENDERED=str(rendered), SAAVN_ALERT_WEBHOOK_URL=webhook)
    subprocess.run(["sh", str(ROOT / "deploy/alertmanager/start.sh"), "--render-only"], env=env, check=True)
    return subprocess.Popen(
        ["prometheus-alertmanager", f"--config.file={rendered}", f"--storage.path={work / 'am-data'}",
         f"--web.listen-address=127.0.0.1:{port}", "--cluster.listen-address="],
        stdout=(work / "alertmanager.log").open("w"), stderr=subprocess.STDOUT)


def start_prometheus(work: Path, port: int, am_port: int, targets: Path) -> subprocess.Popen:
    """Prometheus as docs/deploy.md tells a ``saavn up`` user to run it: the run's file-based targets, the
    deployment's alert rules, the Alertmanager above."""
    shutil.copy(ROOT / "deploy/prometheus/alerts.yml", work / "alerts.yml")
    cfg = {"global": {"scrape_interval": "5s", "evaluation_interval": "5s"}, "rule_files": ["alerts.yml"],
           "alerting": {"alertmanagers": [{"static_configs": [{"targets": [f"127.0.0.1:{am_port}"]}]}]},
           "scrape_configs": [{"job_name": "saavn",
                               "file_sd_configs": [{"files": [str(targets)], "refresh_interval": "5s"}]}]}
    (work / "prometheus.yml").write_text(json.dumps(cfg, indent=1))   # YAML is a superset of JSON
    return subprocess.Popen(
        ["prometheus", f"--config.file={work / 'prometheus.yml'}", f"--storage.tsdb.path={work / 'tsdb'}",
         f"--web.listen-address=127.0.0.1:{port}"],
        stdout=(work / "prometheus.log").open("w"), stderr=subprocess.STDOUT)


class Prom:
    def __init__(self, port: int) -> None:
        self.base = f"http://127.0.0.1:{port}/api/v1"

    def query(self, expr: str) -> list[dict]:
        try:
            return get_json(f"{self.base}/query?" + urllib.parse.urlencode({"query": expr}))["data"]["result"]
        except OSError:
            return []

    def scalar(self, expr: str) -> float | None:
        res = self.query(expr)
        return float(res[0]["value"][1]) if res else None

    def range(self, expr: str, start: float, end: float, step_s: int) -> list[dict]:
        q = urllib.parse.urlencode({"query": expr, "start": start, "end": end, "step": step_s})
        return get_json(f"{self.base}/query_range?" + q, timeout=60)["data"]["result"]


def du_bytes(path: Path) -> int:
    if not path.exists():
        return 0
    # du exits 1 when a file vanishes under it (the synthesis pool renames temp files): its total still stands
    res = subprocess.run(["du", "-sb", str(path)], capture_output=True, text=True)
    return int(res.stdout.split()[0]) if res.stdout.strip() else 0


def learner_pid(run_dir: Path) -> int | None:
    """The running learner's pid (restarts change it), from /proc: the one process whose command line is the
    learner service with this run's --out."""
    want = f"--out={run_dir}"
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                cmd = (p / "cmdline").read_bytes().split(b"\0")
            except OSError:
                continue
            args = [a.decode(errors="replace") for a in cmd]
            if "services.learner" in args and (want in args or str(run_dir) in args):
                return int(p.name)
    return None


def am_active(am_port: int, alertname: str) -> list[dict]:
    try:
        alerts = get_json(f"http://127.0.0.1:{am_port}/api/v2/alerts?"
                          + urllib.parse.urlencode({"filter": f'alertname="{alertname}"'}))
    except OSError:
        return []
    return [a for a in alerts if a["status"]["state"] == "active"]


def wait_until(what: str, pred, timeout_s: float, every_s: float = 2.0, tick=None):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if (v := pred()):
            return v
        if tick:
            tick()
        time.sleep(every_s)
    raise RuntimeError(f"timed out after {timeout_s:.0f} s waiting for {what}")


class Watch:
    """The run and its watchers: sampling once a minute, the learner incident half-way, the read-back at the end."""

    def __init__(self, a: argparse.Namespace) -> None:
        self.a = a
        self.run_dir = Path(a.out).resolve()
        self.report = Path(a.report)
        self.work = self.run_dir.parent / f"{self.run_dir.name}-watch"
        for d in (self.work, self.report):
            d.mkdir(parents=True, exist_ok=True)
        self.ports = {k: free_port() for k in ("prometheus", "alertmanager")}
        self.sink = WebhookSink(self.report / "alerts.jsonl")
        self.prom = Prom(self.ports["prometheus"])
        self.procs: dict[str, subprocess.Popen] = {}
        self.samples: list[dict] = []
        self.t0 = time.time()
        self.last_sample = 0.0

    def start(self) -> None:
        a = self.a
        self.procs["alertmanager"] = start_alertmanager(self.work, self.ports["alertmanager"], self.sink.url)
        self.procs["prometheus"] = start_prometheus(self.work, self.ports["prometheus"], self.ports["alertmanager"],
                                                    self.run_dir / "prometheus_targets.json")
        saavn = str(Path(sys.executable).parent / "saavn")
        cmd = [saavn, "up", "--preset", a.preset, "--variant", a.variant, "--data-root", str(a.data_root),
               "--out", str(self.run_dir), "--steps", str(a.steps), "--workers", str(a.workers),
               "--eval-every", str(a.eval_every), "--eval-episodes", str(a.eval_episodes), "--seed", str(a.seed),
               "--run-id", a.run_id, "--no-final-eval", *a.up_args]
        if (self.run_dir / "checkpoint.pt").exists():
            cmd.append("--resume")
        print("watched run:", " ".join(cmd), flush=True)
        self.procs["saavn_up"] = subprocess.Popen(cmd, stdout=(self.work / "saavn_up.log").open("a"),
                                                  stderr=subprocess.STDOUT, start_new_session=True)
        self.t0 = time.time()

    def sample(self, force: bool = False) -> None:
        if not force and time.time() - self.last_sample < self.a.sample_s:
            return
        self.last_sample = time.time()
        if self.procs["saavn_up"].poll() is not None:
            raise RuntimeError(f"saavn up exited with {self.procs['saavn_up'].returncode}: see "
                               f"{self.work / 'saavn_up.log'}")
        row = {"t": round(time.time() - self.t0, 1), "run_dir_bytes": du_bytes(self.run_dir),
               "rir_bytes": du_bytes(Path(self.a.data_root) / "binaural_rirs"),
               "disk_free_bytes": shutil.disk_usage(self.work).free,
               "steps": self.prom.scalar(f'saavn_learner_steps_trained_total{{run_id="{self.a.run_id}"}}'),
               "version": self.prom.scalar(f'saavn_learner_weights_version{{run_id="{self.a.run_id}"}}'),
               "targets_up": len([r for r in self.prom.query("up == 1")]),
               "rss_bytes": self.prom.scalar(f'sum(process_resident_memory_bytes{{run_id="{self.a.run_id}"}})'),
               "firing": sorted({r["metric"]["alertname"] for r in self.prom.query('ALERTS{alertstate="firing"}')})}
        self.samples.append(row)
        with (self.report / "samples.jsonl").open("a") as fh:
            fh.write(json.dumps(row) + "\n")
        print(f"[{row['t'] / 60:5.1f} min] steps {row['steps']} version {row['version']} targets up "
              f"{row['targets_up']} run dir {row['run_dir_bytes'] / 1e6:.1f} MB RIRs {row['rir_bytes'] / 1e6:.1f} MB "
              f"firing {row['firing']}", flush=True)

    def sleep_until(self, t_rel: float) -> None:
        while time.time() - self.t0 < t_rel:
            self.sample()
            time.sleep(5)

    def incident(self) -> dict:
        """The learner hangs past the rule's ``for:`` (a stopped process: its scrape fails, its heartbeats stop),
        then is killed; ``saavn up`` restarts it with --resume. Times are seconds after the SIGSTOP."""
        pid = wait_until("the learner's pid", lambda: learner_pid(self.run_dir), 60)
        v_before = self.prom.scalar(f'saavn_learner_weights_version{{run_id="{self.a.run_id}"}}')
        t = time.time()
        os.kill(pid, signal.SIGSTOP)
        print(f"incident: learner pid {pid} stopped at version {v_before}", flush=True)
        active = wait_until(f"{ALERT} active at the Alertmanager", lambda: am_active(self.ports["alertmanager"],
                            ALERT), 600, tick=self.sample)
        t_am = time.time() - t
        fired = wait_until(f"the {ALERT} notification at the webhook", lambda: self.sink.first("firing", ALERT, t),
                           300, tick=self.sample)
        t_hook = fired["received"] - t
        while time.time() - t < self.a.hold_s:
            self.sample()
            time.sleep(2)
        os.kill(pid, signal.SIGKILL)
        t_kill = time.time() - t
        print(f"incident: alert active after {t_am:.0f} s, webhook after {t_hook:.0f} s; killed at {t_kill:.0f} s",
              flush=True)
        new_pid = wait_until("the restarted learner", lambda: (p := learner_pid(self.run_dir)) and p != pid and p,
                             300, every_s=1, tick=self.sample)
        resolved = wait_until(f"the {ALERT} resolved notification", lambda: self.sink.first("resolved", ALERT, t),
                              900, tick=self.sample)
        t_res = resolved["received"] - t
        wait_until(f"{ALERT} no longer active", lambda: not am_active(self.ports["alertmanager"], ALERT), 600,
                   tick=self.sample)
        v_after = wait_until("an update after the restart", lambda: (
            v := self.prom.scalar(f'saavn_learner_weights_version{{run_id="{self.a.run_id}"}}')) and v > (v_before or 0)
            and v, 900, tick=self.sample)
        print(f"incident: resolved notification {t_res:.0f} s after the stop; version {v_after}", flush=True)
        return {"at_s": round(t - self.t0, 1), "pid": pid, "restarted_pid": new_pid, "version_before": v_before,
                "version_after": v_after, "alert_active_at_am_s": round(t_am, 1), "webhook_firing_s": round(t_hook, 1),
                "sigkill_s": round(t_kill, 1), "webhook_resolved_s": round(t_res, 1),
                "am_labels": active[0]["labels"], "firing_receiver": fired["message"]["receiver"]}

    def coverage(self, step_s: int = 30) -> list[dict]:
        """Every dashboard query (the run variable set to this run) over the whole run: how many of its steps have
        a value, and its longest gap."""
        start, end = self.t0 + 60, time.time()
        out = []
        for title, expr in make_dashboard.queries(self.a.run_id, rate_window="2m"):
            res = self.prom.range(expr, start, end, step_s)
            stamps = sorted({float(v[0]) for s in res for v in s["values"]})
            gaps = [b - a for a, b in zip([start] + stamps, stamps + [end])]
            out.append({"panel": title, "expr": expr, "series": len(res),
                        "coverage": round(len(stamps) / max(1, int((end - start) // step_s) + 1), 3),
                        "longest_gap_s": round(max(gaps), 1) if gaps else None})
        return out

    def stop(self) -> int | None:
        up = self.procs.get("saavn_up")
        rc = None
        if up and up.poll() is None:
            os.killpg(up.pid, signal.SIGINT)   # Ctrl-C: the learner checkpoints, every child stops
            try:
                rc = up.wait(timeout=300)
            except subprocess.TimeoutExpired:
                os.killpg(up.pid, signal.SIGKILL)
        for name in ("prometheus", "alertmanager"):
            p = self.procs.get(name)
            if p and p.poll() is None:
                p.terminate()
                p.wait(timeout=30)
        self.sink.server.shutdown()
        return rc


def curve_summary(run_dir: Path) -> dict:
    rows = [json.loads(ln) for ln in (run_dir / "curve.jsonl").read_text().splitlines() if ln.strip()] \
        if (run_dir / "curve.jsonl").exists() else []
    evals = [json.loads(ln) for ln in (run_dir / "eval/results.jsonl").read_text().splitlines() if ln.strip()] \
        if (run_dir / "eval/results.jsonl").exists() else []
    log = run_dir / "logs" / "learner.log"
    resumed = [ln.split("saavn.learner: ", 1)[-1].strip() for ln in log.read_text(errors="replace").splitlines()
               if "saavn.learner: resumed" in ln] if log.exists() else []
    return {"updates": len(rows), "last_step": rows[-1]["step"] if rows else 0,
            "last_version": rows[-1]["version"] if rows else 0,
            "evaluations": len({r["policy_version"] for r in evals}), "resumed": resumed}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data-root", required=True, help="a lazy mp3d-like tree (saavn data make --preset mp3d-like "
                    "--rirs lazy)")
    ap.add_argument("--out", default="runs/watched", help="run directory (resumed when it holds a checkpoint)")
    ap.add_argument("--report", default="docs/results/watched", help="where summary.json, samples and plots go")
    ap.add_argument("--minutes", type=float, default=60.0, help="wall-clock length of the watched run")
    ap.add_argument("--incident-at", type=float, default=0.5, help="when the learner hangs, as a fraction of it")
    ap.add_argument("--hold-s", type=float, default=150.0, help="how long the learner stays hung (>= the alert's "
                    "for: of 1 min + evaluation and scrape intervals)")
    ap.add_argument("--preset", default="tiny", help="training preset (networks, PPO)")
    ap.add_argument("--variant", default="saavn:PVC")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--steps", type=int, default=50_000_000, help="step target (the run is stopped at --minutes)")
    ap.add_argument("--eval-every", type=int, default=50)
    ap.add_argument("--eval-episodes", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--run-id", default="mp3d-watched")
    ap.add_argument("--sample-s", type=float, default=60.0, help="disk / progress sample interval")
    ap.add_argument("--up-arg", dest="up_args", action="append", default=[], help="extra saavn up flag (repeatable)")
    a = ap.parse_args(argv)
    for tool in ("prometheus", "prometheus-alertmanager"):
        if not shutil.which(tool):
            print(f"watched_run: {tool} not on PATH (apt-get install prometheus prometheus-alertmanager)",
                  file=sys.stderr)
            return 2
    if not (Path(a.data_root) / "manifest.json").exists():
        print(f"watched_run: {a.data_root} is not a generated tree (no manifest.json)", file=sys.stderr)
        return 2
    w = Watch(a)
    summary: dict = {"machine": describe(), "args": vars(a), "commit": subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=ROOT).stdout.strip()}
    try:
        w.start()
        w.sleep_until(a.minutes * 60 * a.incident_at)
        summary["incident"] = w.incident()
        w.sleep_until(a.minutes * 60)
        w.sample(force=True)
        summary["dashboard"] = w.coverage()
        summary["alerts_fired"] = sorted({al["labels"]["alertname"] for m in w.sink.messages
                                          for al in m["message"]["alerts"] if m["message"]["status"] == "firing"})
        summary["duration_s"] = round(time.time() - w.t0, 1)
    finally:
        summary["saavn_up_rc"] = w.stop()
    summary["training"] = curve_summary(w.run_dir)
    s0, s1 = w.samples[0], w.samples[-1]
    hours = max(1e-9, (s1["t"] - s0["t"]) / 3600)
    summary["disk_growth_bytes_per_hour"] = {k: round((s1[k] - s0[k]) / hours) for k in ("run_dir_bytes", "rir_bytes")}
    (w.report / "summary.json").write_text(json.dumps(summary, indent=1))
    empty = [d["panel"] for d in summary["dashboard"] if d["series"] == 0]
    print(json.dumps({k: summary[k] for k in ("incident", "alerts_fired", "disk_growth_bytes_per_hour", "training")},
                     indent=1))
    print(f"dashboard: {len(summary['dashboard'])} queries, {len(empty)} without data {empty}; lowest coverage "
          f"{min(d['coverage'] for d in summary['dashboard'])}")
    return 0 if not empty else 1


if __name__ == "__main__":
    sys.exit(main())
