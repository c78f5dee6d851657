"""Docker plumbing of the compose test (tests/test_compose.py): a daemon, the offline images, a compose project.

Images build without any registry: a Debian bookworm base from ``debootstrap`` loaded with ``docker import``
(cached by tag), the project image from deploy/Dockerfile with a wheelhouse made on the host by ``pip download``
(cached on disk, refreshed incrementally), and Prometheus from Debian's package on the same base. Caches speed up
a second run on one machine; a machine without them builds everything (a few minutes).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
CACHE = Path(os.environ.get("SAAVN_COMPOSE_CACHE", "/var/cache/saavn-compose-test"))
BASE_TAG = "saavn-base:bookworm"          # bump the suffix below when the debootstrap recipe changes
BASE_RECIPE = "debootstrap --variant=minbase --include=python3,python3-venv,ca-certificates bookworm"
IMAGE = "saavn:compose-test"
PROM_IMAGE = "saavn-prometheus:compose-test"
AM_IMAGE = "saavn-alertmanager:compose-test"
# the webhook receiver of the test: prints every notification the Alertmanager POSTs, one JSON line each
ALERT_SINK = """
import http.server, sys
class H(http.server.BaseHTTPRequestHandler):
    def do_POST(self):
        body = self.rfile.read(int(self.headers.get('Content-Length', 0)))
        print('ALERT ' + body.decode(), flush=True)
        self.send_response(200); self.end_headers()
    def log_message(self, *a):
        pass
http.server.ThreadingHTTPServer(('0.0.0.0', 8080), H).serve_forever()
"""


def run(cmd: list[str], timeout: float = 600, check: bool = True, env: dict | None = None,
        **kw) -> subprocess.CompletedProcess:
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env, **kw)
    if check and res.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd[:6])} ... failed ({res.returncode}):\n{(res.stdout + res.stderr)[-4000:]}")
    return res


# ------------------------------------------------------------------------------------------------ daemon
class Daemon:
    """A reachable Docker engine: the one running, else a ``dockerd`` started here (stopped by ``close``)."""

    def __init__(self) -> None:
        self.proc: subprocess.Popen | None = None
        self.docker = shutil.which("docker") or ""

    def ping(self) -> bool:
        return bool(self.docker) and subprocess.run([self.docker, "info", "--format", "{{.ServerVersion}}"],
                                                    capture_output=True, timeout=30).returncode == 0

    def ensure(self, timeout_s: float = 60.0) -> str | None:
        """None when an engine answers; else one line saying why there is none (the test skips with it)."""
        if not self.docker:
            return "no docker CLI (apt-get install docker.io)"
        if self.ping():
            return None
        dockerd = shutil.which("dockerd")
        if dockerd is None:
            return "no Docker daemon running and no dockerd to start (apt-get install docker.io)"
        if os.geteuid() != 0:
            return "no Docker daemon running, and starting dockerd needs root"
        log = open("/tmp/saavn-compose-dockerd.log", "ab")
        self.proc = subprocess.Popen([dockerd], stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if self.proc.poll() is not None:
                break
            if self.ping():
                return None
            time.sleep(0.5)
        tail = Path("/tmp/saavn-compose-dockerd.log").read_text(errors="replace").strip().splitlines()[-1:] or ["?"]
        self.close()
        return f"dockerd did not start: {tail[0][:200]}"

    def close(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        self.proc = None


def running_daemon(test: str) -> Daemon:
    """A reachable engine for ``test`` (its name, in the skip line), or the test skips saying why there is none."""
    d = Daemon()
    why = d.ensure()
    if why:
        pytest.skip(f"{test}: {why}")
    return d


def compose_command(docker: str) -> list[str] | None:
    """``docker compose`` (v2 plugin) where it works, else ``docker-compose`` (v1, Debian bookworm's)."""
    if subprocess.run([docker, "compose", "version"], capture_output=True, timeout=30).returncode == 0:
        return [docker, "compose"]
    v1 = shutil.which("docker-compose")
    return [v1] if v1 else None


def image_exists(docker: str, tag: str) -> bool:
    return subprocess.run([docker, "image", "inspect", tag], capture_output=True, timeout=30).returncode == 0


# ------------------------------------------------------------------------------------------------ images
def base_image(docker: str) -> str:
    """The Debian base, built once per machine (``docker import`` of a debootstrap tree) and kept by tag."""
    if image_exists(docker, BASE_TAG):
        return "cached"
    if shutil.which("debootstrap") is None:
        raise RuntimeError("debootstrap is missing (apt-get install debootstrap)")
    tree = CACHE / "rootfs"
    shutil.rmtree(tree, ignore_errors=True)
    tree.parent.mkdir(parents=True, exist_ok=True)
    run(["debootstrap", *BASE_RECIPE.split()[1:-1], "bookworm", str(tree)], timeout=900)
    for junk in ("var/cache/apt/archives", "var/lib/apt/lists"):
        for p in (tree / junk).glob("*"):
            if p.is_file():
                p.unlink()
    tar = subprocess.Popen(["tar", "-C", str(tree), "-c", "."], stdout=subprocess.PIPE)
    res = subprocess.run([docker, "import", "-c", "ENV LANG=C.UTF-8", "-", BASE_TAG], stdin=tar.stdout,
                         capture_output=True, text=True, timeout=600)
    tar.stdout.close()
    tar.wait()
    shutil.rmtree(tree, ignore_errors=True)
    if res.returncode != 0:
        raise RuntimeError(f"docker import failed: {res.stderr[-2000:]}")
    return "built"


def wheelhouse() -> Path:
    """Every wheel the image needs (torch's CPU build as the host's pip resolves it, the project's dependencies,
    the build backend); ``pip download`` skips files already there, so a warm cache costs seconds."""
    dest = CACHE / "wheels"
    dest.mkdir(parents=True, exist_ok=True)
    run([sys.executable, "-m", "pip", "download", "-q", "-d", str(dest), "torch==2.13.0", "setuptools>=68",
         "wheel", str(ROOT)], timeout=900)
    return dest


def debian_deb(package: str = "prometheus") -> Path:
    """Debian's package file (``apt-get download``; ``apt-get update`` first if the lists are stale)."""
    dest = CACHE / "debs"
    dest.mkdir(parents=True, exist_ok=True)
    if not list(dest.glob(f"{package}_*.deb")):
        res = run(["apt-get", "download", package], cwd=dest, check=False, timeout=300)
        if res.returncode != 0:
            run(["apt-get", "update", "-qq"], timeout=300)
            run(["apt-get", "download", package], cwd=dest, timeout=300)
    return sorted(dest.glob(f"{package}_*.deb"))[-1]


def prometheus_deb() -> Path:
    return debian_deb("prometheus")


def _link_tree(src: Path, dst: Path) -> None:
    """Hard links where possible (same file system), copies otherwise."""
    dst.mkdir(parents=True, exist_ok=True)
    for f in src.iterdir():
        if f.is_file():
            try:
                os.link(f, dst / f.name)
            except OSError:
                shutil.copy2(f, dst / f.name)


def build_project_image(docker: str, wheels: Path, work: Path) -> None:
    """deploy/Dockerfile, offline: local base + wheelhouse. The context holds only what the image needs (the
    classic builder reads no per-Dockerfile ignore file, and the checkout may hold a venv and data)."""
    ctx = work / "ctx"
    shutil.rmtree(ctx, ignore_errors=True)
    (ctx / "deploy").mkdir(parents=True)
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(ROOT / name, ctx / name)
    for pkg in ("saavn_common", "services"):
        shutil.copytree(ROOT / pkg, ctx / pkg, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    shutil.copy2(DEPLOY / "Dockerfile", ctx / "deploy" / "Dockerfile")
    _link_tree(wheels, ctx / "deploy" / "wheels")
    run([docker, "build", "-q", "-f", str(ctx / "deploy" / "Dockerfile"), "--build-arg", f"BASE_IMAGE={BASE_TAG}",
         "--build-arg", "WHEELHOUSE=deploy/wheels", "-t", IMAGE, str(ctx)], timeout=1200)
    shutil.rmtree(ctx, ignore_errors=True)


def build_prometheus_image(docker: str, deb: Path, work: Path, folder: str = "prometheus",
                           tag: str = PROM_IMAGE) -> None:
    """deploy/<folder>/Dockerfile (Prometheus, or the Alertmanager) offline from its Debian package file."""
    ctx = work / f"{folder}-ctx"
    shutil.rmtree(ctx, ignore_errors=True)
    (ctx / "debs").mkdir(parents=True)
    shutil.copy2(DEPLOY / folder / "Dockerfile", ctx / "Dockerfile")
    shutil.copy2(deb, ctx / "debs" / deb.name)
    run([docker, "build", "-q", "--build-arg", f"BASE_IMAGE={BASE_TAG}", "-t", tag, str(ctx)], timeout=600)
    shutil.rmtree(ctx, ignore_errors=True)


def build_alertmanager_image(docker: str, deb: Path, work: Path) -> None:
    build_prometheus_image(docker, deb, work, "alertmanager", AM_IMAGE)


def override_file(path: Path) -> Path:
    """The changes to deploy/docker-compose.yml: which images run (the locally built ones), plus the webhook
    receiver the test points SAAVN_ALERT_WEBHOOK_URL at."""
    services = {s: {"image": IMAGE} for s in ("certs", "router", "data", "learner", "sim_worker", "evaluator")}
    services["prometheus"] = {"image": PROM_IMAGE}
    services["alertmanager"] = {"image": AM_IMAGE}
    # test-only addition: the webhook receiver the Alertmanager notifies (SAAVN_ALERT_WEBHOOK_URL points at it)
    services["alert_sink"] = {"image": IMAGE, "restart": "no", "entrypoint": ["python", "-u", "-c", ALERT_SINK]}
    path.write_text(json.dumps({"services": services}, indent=1))  # JSON is YAML
    return path


# ------------------------------------------------------------------------------------------------ project
class Project:
    """One compose project of the real deploy/docker-compose.yml plus the image override."""

    def __init__(self, docker: str, compose: list[str], name: str, override: Path, env: dict[str, str]) -> None:
        self.docker, self.name = docker, name
        self.base = [*compose, "-p", name, "-f", str(DEPLOY / "docker-compose.yml"), "-f", str(override)]
        self.env = {**os.environ, **env}

    def compose(self, *args: str, timeout: float = 600, check: bool = True,
                env: dict | None = None) -> subprocess.CompletedProcess:
        return run([*self.base, *args], timeout=timeout, check=check, env={**self.env, **(env or {})})

    def popen(self, *args: str, log: Path, env: dict | None = None) -> subprocess.Popen:
        fh = open(log, "w")
        return subprocess.Popen([*self.base, *args], stdout=fh, stderr=subprocess.STDOUT,
                                env={**self.env, **(env or {})}, start_new_session=True)

    def containers(self, service: str | None = None, all_: bool = True) -> list[str]:
        cmd = [self.docker, "ps", "-q", "--no-trunc", "--filter", f"label=com.docker.compose.project={self.name}"]
        if all_:
            cmd.insert(2, "-a")
        if service:
            cmd += ["--filter", f"label=com.docker.compose.service={service}"]
        return sorted(run(cmd, timeout=60).stdout.split())

    def inspect(self, cid: str) -> dict:
        return json.loads(run([self.docker, "inspect", cid], timeout=60).stdout)[0]

    def state(self, cid: str) -> dict:
        return self.inspect(cid)["State"]

    def restarts(self, cid: str) -> int:
        return int(self.inspect(cid)["RestartCount"])

    def logs(self, cid: str) -> list[str]:
        res = subprocess.run([self.docker, "logs", cid], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                             text=True, timeout=60, errors="replace")
        return res.stdout.splitlines()

    def crash(self, cid: str) -> None:
        """SIGKILL the container's main process from the host: what an OOM kill or a segfault looks like to
        Docker, so the restart policy applies (``docker kill`` counts as a manual stop and is never restarted)."""
        pid = int(self.state(cid)["Pid"])
        if pid <= 0:
            raise RuntimeError(f"container {cid[:12]} is not running")
        os.kill(pid, 9)

    def resources(self) -> dict[str, list[str]]:
        label = f"label=com.docker.compose.project={self.name}"
        out = {}
        for kind in ("container", "volume", "network"):
            cmd = [self.docker, kind, "ls", "-q", "--filter", label]
            if kind == "container":
                cmd.insert(3, "-a")
            out[kind] = run(cmd, timeout=60).stdout.split()
        return out

    def volume(self, short: str) -> str:
        return f"{self.name}_{short}"

    def in_volume(self, script: str, timeout: float = 300) -> str:
        """Run a Python snippet in a throwaway container of the project image with the runs/data volumes."""
        res = run([self.docker, "run", "--rm", "--network", "none", "-v", f"{self.volume('runs')}:/runs",
                   "-v", f"{self.volume('data')}:/data", "--entrypoint", "python", IMAGE, "-c", script],
                  timeout=timeout)
        return res.stdout

