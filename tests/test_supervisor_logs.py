"""Children's logs under saavn up roll over by size (bounded on a long run) and keep the child's last error line."""

from __future__ import annotations

import os
import sys

import pytest

from services.app.cluster import cpu_split
from services.app.supervisor import Child, ClusterError, RotatingLog, Supervisor, last_error_line


def test_rotating_log_stays_bounded_and_keeps_the_newest_lines(tmp_path):
    log = RotatingLog(tmp_path / "w.log", max_bytes=1000, backups=2)
    for i in range(500):
        log.write(f"line {i:04d} ".encode() + b"x" * 40 + b"\n")
    log.close()
    files = sorted(p.name for p in tmp_path.iterdir())
    assert files == ["w.log", "w.log.1", "w.log.2"]
    assert all(p.stat().st_size <= 1000 for p in tmp_path.iterdir())
    assert (tmp_path / "w.log").read_text().splitlines()[-1].startswith("line 0499")
    assert (tmp_path / "w.log.1").read_text().splitlines()[-1] < (tmp_path / "w.log").read_text().splitlines()[0]


def test_a_supervised_child_logs_through_the_pump_and_its_error_line_is_read(tmp_path):
    sup = Supervisor(budget=0, log_max_bytes=10_000, say=lambda _line: None)
    code = "import sys\nfor i in range(2000): print('chatter', i)\nprint('error: --data-root /x does not exist')\nsys.exit(2)"
    c = sup.add(Child("w", [sys.executable, "-c", code], tmp_path / "logs" / "w.log"))
    sup.spawn(c)
    c.proc.wait(30)
    with pytest.raises(ClusterError) as ei:  # a user error (exit 2) ends the run, naming the child's own error line
        sup.poll()
    assert "w exited with code 2" in str(ei.value) and "error: --data-root /x does not exist" in str(ei.value)
    sup.stop()
    assert last_error_line(tmp_path / "logs" / "w.log") == "error: --data-root /x does not exist"
    assert sum(p.stat().st_size for p in (tmp_path / "logs").iterdir()) <= 4 * 10_000
    assert (tmp_path / "logs" / "w.log.1").is_file()  # 2000 lines of chatter rolled the log over


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="pinning needs at least 2 CPUs")
def test_pin_cpus_puts_the_learner_on_its_own_cpu(tmp_path):
    """saavn up --pin-cpus: the learner alone on one CPU, every other child on the rest (measured in the child)."""
    learner_cpus, actor_cpus = cpu_split(True)
    assert learner_cpus and actor_cpus and not set(learner_cpus) & set(actor_cpus)
    assert set(learner_cpus) | set(actor_cpus) == os.sched_getaffinity(0) and cpu_split(False) == ((), ())
    sup = Supervisor(budget=0, say=lambda _line: None)
    code = "import os, time; print('cpus', sorted(os.sched_getaffinity(0)), flush=True); time.sleep(1)"
    kids = [sup.add(Child(name, [sys.executable, "-c", code], tmp_path / f"{name}.log", cpus=cpus))
            for name, cpus in (("learner", learner_cpus), ("sim_worker-1", actor_cpus))]
    for c in kids:  # both alive at once: they share the first one's process group
        sup.spawn(c)
    for c in kids:
        c.proc.wait(30)
    sup.stop()
    assert f"cpus {sorted(learner_cpus)}" in (tmp_path / "learner.log").read_text()
    assert f"cpus {sorted(actor_cpus)}" in (tmp_path / "sim_worker-1.log").read_text()
