"""Bad input from a user gets one clear line and a non-zero exit, never a traceback, and overwrites nothing."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from test_cluster_integration import small_tree  # noqa: F401  (the shared generated tree fixture)

ROOT = Path(__file__).resolve().parents[1]
ENV = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")


def _run(args: list[str], timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *args], cwd=ROOT, env=ENV, capture_output=True, text=True,
                          timeout=timeout, stdin=subprocess.DEVNULL)


def _one_error_line(p: subprocess.CompletedProcess, needle: str) -> None:
    assert p.returncode != 0, p.stdout + p.stderr
    assert "Traceback" not in p.stderr, p.stderr
    errs = [ln for ln in p.stderr.splitlines() if ln.startswith("error:")]
    assert len(errs) == 1 and needle in errs[0], p.stderr


def test_learner_refuses_zero_steps(small_tree, tmp_path):  # noqa: F811
    p = _run(["-m", "services.learner", "--connect", "tcp/127.0.0.1:1", "--run-id", "x", "--data-root",
              str(small_tree), "--out", str(tmp_path / "run"), "--steps", "0"])
    _one_error_line(p, "--steps must be >= 1")
    assert not (tmp_path / "run").exists()


def test_busy_metrics_port_is_one_line(small_tree, tmp_path):  # noqa: F811
    from saavn_common.bus.session import free_port

    with socket.socket() as s:
        s.bind(("0.0.0.0", 0))
        s.listen()
        busy = s.getsockname()[1]
        port = free_port()
        p = subprocess.Popen([sys.executable, "-m", "saavn_common.bus.router", "--listen", f"tcp/127.0.0.1:{port}"],
                             cwd=ROOT, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            q = _run(["-m", "services.learner", "--connect", f"tcp/127.0.0.1:{port}", "--run-id", "x",
                      "--data-root", str(small_tree), "--out", str(tmp_path / "run"), "--steps", "10",
                      "--metrics-port", str(busy), "--no-shm"])
        finally:
            p.terminate()
            p.wait(10)
    _one_error_line(q, f"--metrics-port {busy}")


def test_random_bytes_checkpoint_on_resume_is_refused_and_kept(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    junk = os.urandom(4096)
    (run / "checkpoint.pt").write_bytes(junk)
    (run / "config.json").write_text("{}")
    p = _run(["-m", "services.app.cli", "train", "--local", "--out", str(run), "--resume", "--data-root",
              str(ROOT / "tests")])
    assert p.returncode != 0 and "Traceback" not in p.stderr
    from saavn_common.errors import UserError
    from saavn_common.rl.checkpoint import read_checkpoint
    with pytest.raises(UserError, match="not a saavn checkpoint"):
        read_checkpoint(run / "checkpoint.pt", __import__("torch").device("cpu"))
    assert (run / "checkpoint.pt").read_bytes() == junk


@pytest.mark.skipif(os.geteuid() == 0, reason="root ignores directory permissions")
def test_read_only_out_dir_is_one_line(small_tree, tmp_path):  # noqa: F811
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    p = _run(["-m", "services.app.cli", "train", "--local", "--out", str(ro / "run"), "--data-root", str(small_tree),
              "--steps", "16"])
    _one_error_line(p, "permission denied")


def test_permission_error_becomes_one_line(monkeypatch, capsys):
    from services.app import cli

    def boom(_args):
        raise PermissionError(13, "Permission denied", "/ro/run/config.json")
    monkeypatch.setattr(cli, "build_parser", lambda: _parser_with(boom))
    assert cli.main(["x"]) == 2
    err = capsys.readouterr().err
    assert err.strip() == "error: /ro/run/config.json: permission denied"


def _parser_with(func):
    import argparse

    p = argparse.ArgumentParser()
    p.add_argument("cmd")
    p.add_argument("--log-level", default="INFO")
    p.set_defaults(func=func)
    return p


def test_saavn_up_refuses_a_mistyped_data_root(tmp_path):
    typo = tmp_path / "data" / "tinyy"
    p = _run(["-m", "services.app.cli", "up", "--preset", "tiny", "--steps", "10", "--out", str(tmp_path / "run"),
              "--data-root", str(typo)])
    _one_error_line(p, f"--data-root {typo} does not exist")
    assert not typo.exists()


@pytest.mark.integration
def test_saavn_up_refuses_a_config_mistake_itself_before_any_child(small_tree, tmp_path):  # noqa: F811
    """(Before issue 22 the learner child met it: rc 1 with its error line relayed, after the router and learner
    had started and certs/ + cluster.json were written.)"""
    p = _run(["-m", "services.app.cli", "up", "--preset", "tiny", "--variant", "avn", "--steps", "10", "--out",
              str(tmp_path / "run"), "--data-root", str(small_tree), "--set", "ppo.no_such_key=1",
              "--no-final-eval"], timeout=180)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    _one_error_line(p, "no_such_key")
    assert "learner exited" not in p.stderr and not (tmp_path / "run").exists()


@pytest.mark.parametrize("flags, needle", [
    (["--workers", "0"], "--workers must be >= 1"),
    (["--workers", "0", "--remote-workers", "2"], "--remote-workers needs --listen HOST:PORT"),
    (["--remote-workers", "-1", "--listen", "127.0.0.1:7999"], "--remote-workers must be >= 0"),
])
def test_saavn_up_refuses_a_run_without_workers_or_remote_workers_without_listen(flags, needle, tmp_path):
    p = _run(["-m", "services.app.cli", "up", "--preset", "tiny", "--steps", "10", "--out", str(tmp_path / "run"),
              *flags])
    _one_error_line(p, needle)
    assert not (tmp_path / "run").exists()
