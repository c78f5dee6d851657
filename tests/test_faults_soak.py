"""A random-fault soak of `saavn up` (issue 22; `make test-faults`, so `.ci/run`): for SAAVN_SOAK_S (600 s) a
random fault every 45–90 s — kill -9 or SIGSTOP (10–30 s) of a random child: a sim worker, the router, the
evaluator, the learner, and the learner again shortly after its restart, before its first checkpoint of that
life — seeded (SAAVN_SOAK_SEED). Each kind comes once before any repeats. Prints the per-fault recovery times
(fault, or SIGCONT, to the learner's next update) and the summary; docs/faults.md has a run.

How fast a 2-core machine trains depends on what else runs on it (4x between an idle and a loaded CI VM), so no
--steps makes a run last exactly the fault window. The soak's `saavn up` therefore has a --steps it never
reaches, is stopped with SIGTERM (Ctrl-C) when the window ends, and the run is finished by `saavn up --resume
--steps <the checkpoint's step + SAAVN_SOAK_TAIL (1 280)>`, which must exit 0 at --steps with the final table
printed and written; the learner's recordings must hold every update of every life, and each learner crash
must have lost at most dist.ckpt_every_s of training (+ one update).
"""

from __future__ import annotations

import os
import random
import re
import signal
import time

import pytest

from system_tools import stop_process
from test_cluster_integration import small_tree  # noqa: F401  (the shared generated tree fixture)
from test_faults_progress import log_text, pid_of, stamp, up

pytestmark = [pytest.mark.faults, pytest.mark.integration]

SOAK_S = float(os.environ.get("SAAVN_SOAK_S", "600"))
SEED = int(os.environ.get("SAAVN_SOAK_SEED", "22"))
TAIL = int(os.environ.get("SAAVN_SOAK_TAIL", "1280"))
CKPT_EVERY_S = 30.0  # the default dist.ckpt_every_s
KINDS = ("kill:sim_worker", "kill:router", "kill:evaluator", "kill:learner", "kill:learner-early", "stop:any")
CHILDREN = ("router", "learner", "sim_worker-1", "sim_worker-2", "evaluator")


def updates(run) -> list[tuple[float, int, int]]:
    """(time, version, step) of every update line in the learner's log, all lives."""
    return [(stamp(x), int(m.group(1)), int(m.group(2))) for x in log_text(run, "learner").splitlines()
            for m in [re.search(r" v(\d+) step (\d+)/", x)] if m]


def lives(run) -> list[list[str]]:
    """The learner's log split into lives: every restart runs with --resume and logs where it resumed (or that
    there was no checkpoint) before it trains, after the last line of the life before it."""
    out: list[list[str]] = [[]]
    for x in log_text(run, "learner").splitlines():
        if "saavn.learner: resumed " in x or "saavn.learner: --resume: no checkpoint" in x:
            out.append([])
        out[-1].append(x)
    return out


def wait_next_update(run, after: float, proc, timeout_s: float = 240) -> float:
    """Seconds from ``after`` (a time.time()) to the learner's first update logged after it."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end and proc.poll() is None:
        later = [t for t, _, _ in updates(run) if t > after]
        if later:
            return min(later) - after
        time.sleep(0.5)
    return float("nan")


def lost_per_crash(run) -> list[tuple[int, float]]:
    """Per learner crash: (env steps lost, seconds of training lost) — from the killed life's last update back to
    the checkpoint the next life resumed from (or to the killed life's first update, when it wrote none). A crash
    after which the next life resumes at the dead one's last step lost nothing (its start-up is not training)."""
    out = []
    ls = lives(run)
    for dead, nxt in zip(ls, ls[1:]):
        resumed = next((x for x in nxt[:1] if "resumed " in x), None)
        last = [x for x in dead if re.search(r" v\d+ step \d+/", x)]
        if resumed is None or not last:
            continue
        step = int(re.search(r"step (\d+)", resumed).group(1))
        lost_steps = int(re.search(r" step (\d+)/", last[-1]).group(1)) - step
        if lost_steps <= 0:  # the checkpoint held all the dead life had trained: nothing lost (its start-up time
            out.append((0, 0.0))  # before the first update is not training)
            continue
        # from the checkpoint the next life resumed from when the dead life wrote it (exact step: 128 is not 1280),
        # else from the dead life's first update (its start-up before that trained nothing)
        ck = [x for x in dead if re.search(rf"checkpoint: version \d+, step {step}$", x)]
        since = stamp(ck[-1]) if ck else stamp(last[0])
        out.append((lost_steps, stamp(last[-1]) - since))
    return out


@pytest.mark.soak
@pytest.mark.timeout(int(SOAK_S) + 1500)
def test_random_fault_soak_finishes_at_steps_with_the_table_and_every_update_recorded(small_tree,  # noqa: F811
                                                                                      tmp_path):
    rng = random.Random(SEED)
    run = tmp_path / "run"
    args = ("--eval-every", "20", "--eval-episodes", "2", "--restart-budget", "50")
    proc, lines = up(run, small_tree, 10_000_000, *args)
    plan = list(rng.sample(KINDS, len(KINDS)))
    faults: list[str] = []
    try:
        t0 = time.monotonic()
        while not updates(run):
            assert proc.poll() is None and time.monotonic() - t0 < 300, "\n".join(lines.lines[-30:])
            time.sleep(1)
        t_start = time.monotonic()
        while time.monotonic() - t_start < SOAK_S and proc.poll() is None:
            time.sleep(rng.uniform(45, 90))
            assert proc.poll() is None, "\n".join(lines.lines[-40:])
            kind = plan.pop(0) if plan else rng.choice(KINDS)
            child = {"kill:sim_worker": rng.choice(("sim_worker-1", "sim_worker-2")), "kill:router": "router",
                     "kill:evaluator": "evaluator", "kill:learner": "learner", "kill:learner-early": "learner",
                     "stop:any": rng.choice(CHILDREN)}[kind]
            v = max((u[1] for u in updates(run)), default=-1)
            if kind == "kill:learner-early":  # a fresh life, killed before its first (timer) checkpoint
                os.kill(pid_of(run, "learner"), signal.SIGKILL)
                old = pid_of(run, "learner")
                n = len(lives(run))
                end = time.monotonic() + 120
                while len(lives(run)) <= n or not any(re.search(r" v\d+ step ", x) for x in lives(run)[-1]):
                    assert time.monotonic() < end, "the learner did not come back"
                    time.sleep(0.5)
                time.sleep(rng.uniform(1, 8))  # (its first timer checkpoint comes after CKPT_EVERY_S)
                os.kill(pid_of(run, "learner", not_pid=old), signal.SIGKILL)
            t_fault = time.time()
            if kind.startswith("kill:"):
                if kind != "kill:learner-early":
                    os.kill(pid_of(run, child), signal.SIGKILL)
                t_end = t_fault
            else:
                pid = pid_of(run, child)
                os.kill(pid, signal.SIGSTOP)
                held = rng.uniform(10, 30)
                time.sleep(held)
                os.kill(pid, signal.SIGCONT)
                t_end = time.time()
            rec = wait_next_update(run, t_end, proc)
            line = (f"[{time.monotonic() - t_start:5.0f}s] {kind:<20} {child:<13} at v{v}: next update "
                    f"{rec:.1f} s after the fault" + (f" ended ({t_end - t_fault:.0f} s stopped)"
                                                      if t_end > t_fault else ""))
            faults.append(line)
            print(line, flush=True)
        soak_s = time.monotonic() - t_start
        proc.send_signal(signal.SIGTERM)   # the window is over: stop (the learner checkpoints) ...
        assert proc.wait(timeout=120) == 143, "\n".join(lines.lines[-40:])
        step = __import__("torch").load(run / "checkpoint.pt", weights_only=False)["step"]
        steps = step + TAIL                # ... and finish the run at --steps
        proc, lines = up(run, small_tree, steps, *args, "--resume")
        rc = proc.wait(timeout=900)
        out = "\n".join(lines.lines)
        assert rc == 0, out[-4000:]
        assert "the trained agent against the random baseline" in out, out[-3000:]
        assert (run / "eval" / "table.md").is_file()
        ckpt = __import__("torch").load(run / "checkpoint.pt", weights_only=False)
        assert ckpt["step"] >= steps
        # every update of every life is in the learner's recordings (a killed writer's file salvaged)
        from saavn_common.bus.recording import find_recordings, read_messages
        files = [f for f in find_recordings(run / "recordings") if f.name.startswith("learner-")]
        recorded = {(m["version"], m["steps"]) for _, _, m in read_messages(files, ["/train/metrics"])}
        logged = {(v, s) for _, v, s in updates(run)}
        assert logged <= recorded, sorted(logged - recorded)[:10]
        lost = lost_per_crash(run)
        assert all(secs <= CKPT_EVERY_S + 15 for _, secs in lost), lost
        print(f"soak: {len(faults)} faults in {soak_s:.0f} s (seed {SEED}), run finished at step {ckpt['step']} "
              f"(v{ckpt['version']}), rc {rc}; learner lives {len(lives(run))}; lost per learner crash (steps, s of "
              f"training): {lost}; {len(recorded)} updates recorded")
    finally:
        stop_process(proc, 30)


def test_lost_per_crash_counts_training_not_start_up_and_matches_checkpoints_exactly(tmp_path):
    """The soak's measure on a learner log of four lives: a checkpoint at step 1280 must not be taken for the one at
    128, a life killed before training anything lost nothing, and one without its own checkpoint counts from its
    first update, not from its start-up."""
    L = "saavn.learner"
    log = "\n".join([
        f"2026-01-01 00:00:00,000 INFO {L}: --resume: no checkpoint in run yet, starting a new run",
        f"2026-01-01 00:00:40,000 INFO {L}: v1 step 64/9999  1 steps/s",
        f"2026-01-01 00:00:41,000 INFO {L}: checkpoint: version 2, step 128",
        f"2026-01-01 00:00:50,000 INFO {L}: checkpoint: version 20, step 1280",
        f"2026-01-01 00:00:51,000 INFO {L}: v21 step 1344/9999  1 steps/s",
        # life 2 resumed from 1280 (killed 1 s after the last update: 64 steps, 1 s lost)
        f"2026-01-01 00:01:40,000 INFO {L}: resumed run at version 20, step 1280 (epoch 2)",
        # ... killed before its first update; life 3 resumes from the same checkpoint: nothing lost
        f"2026-01-01 00:02:30,000 INFO {L}: resumed run at version 20, step 1280 (epoch 3)",
        f"2026-01-01 00:03:10,000 INFO {L}: v21 step 1344/9999  1 steps/s",
        f"2026-01-01 00:03:15,000 INFO {L}: v22 step 1408/9999  1 steps/s",
        # life 4: resumed at 1280 again (life 3 wrote no checkpoint): 128 steps over 5 s of training, not 45 s
        f"2026-01-01 00:04:00,000 INFO {L}: resumed run at version 20, step 1280 (epoch 4)"])
    (tmp_path / "logs").mkdir()
    (tmp_path / "logs" / "learner.log").write_text(log + "\n")
    assert lost_per_crash(tmp_path) == [(64, 1.0), (128, 5.0)]
