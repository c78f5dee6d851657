"""MCAP recordings round-trip (Foxglove-style JSON channels) and `saavn episodes render` draws them without data."""

from __future__ import annotations

import json

import numpy as np
import pytest
from mcap.reader import make_reader

from saavn_common.bus.recording import (TOPIC_EPISODE, TOPIC_METRICS, TOPIC_SCENE, EpisodeTrace, Recorder,
                                        find_recordings, read_episodes, read_messages, scene_record)
from services.app.cli import main as saavn_main
from saavn_common.env.sim import FORWARD, LEFT, RIGHT, STOP, move

from env_world import make_scene


def walk(scene, actions, start=0, theta=0, attacker=(8, 90, 3, 1), env="P_random", eid="e1"):
    """Drive the SoundSpaces motion rule over a real scene graph and trace agent + one attacker."""
    trace = EpisodeTrace(scene, eid, goal_node=scene.nodes[-1], env=env, split="val_telephone", policy_version=3,
                         sound="telephone", num_attackers=1)
    node, att = start, np.array(attacker)
    trace.pose(node, theta, att[None])
    for t, a in enumerate(actions):
        node, theta, _ = move(scene, node, theta, a)
        nxt = scene.neighbor_in_direction(int(att[0]), (270 - int(att[1])) % 360)
        applied = np.array([FORWARD if nxt is not None else LEFT, (att[2] + 1) % 11, att[3]])
        att = np.array([nxt if nxt is not None else att[0], att[1], applied[1], applied[2]])
        trace.step(a, -0.01 + 0.1 * t, applied[None])
        trace.pose(node, theta, att[None])
    return trace.finish({"success": 1.0, "spl": 0.8, "reward": 1.2, "dtg": float("nan")})


def test_round_trip_and_render(tmp_path, capsys):
    scene = make_scene("room", rows=3, cols=4)
    other = make_scene("hall", rows=2, cols=5)
    run = tmp_path / "run"
    acts = [RIGHT, FORWARD, FORWARD, LEFT, FORWARD, STOP]
    with Recorder(run / "recordings", "evaluator", max_messages=5) as rec:
        assert not find_recordings(run)  # in-progress segment stays hidden
        for v in range(3):
            rec.write_metrics({"version": v, "steps": 300 * v, "loss": {"agent": 0.5, "attacker": np.float32(0.25)}})
        rec.write_episode(walk(scene, acts), scene)
        rec.write_episode(walk(scene, acts[:3], eid="e2"), scene)
        rec.write_episode(walk(other, [FORWARD, STOP], env="clean", eid="e3"), other)
    paths = find_recordings(run)
    assert len(paths) >= 2  # rolled over: the scene is written again in each segment that needs it
    metrics = [m for t, _, m in read_messages(paths, [TOPIC_METRICS])]
    assert [m["version"] for m in metrics] == [0, 1, 2] and metrics[2]["loss"]["attacker"] == 0.25

    eps = list(read_episodes(run))
    assert [e.episode_id for e, _ in eps] == ["e1", "e2", "e3"]
    e1, sc1 = eps[0]
    assert sc1["scene"] == "room" and sc1 == json.loads(json.dumps(scene_record(scene)))
    assert len(e1.agent["positions"]) == len(acts) + 1 and len(e1.rewards) == len(acts)
    assert e1.agent["nodes"][:3] == [0, 0, 1]  # turned right (theta 0 -> 270 = facing +x), then forward
    assert e1.attackers[0]["volumes"][1:] == [4, 5, 6, 7, 8, 9] and len(e1.attackers[0]["actions"]) == len(acts)
    assert e1.metrics["dtg"] is None  # NaN becomes JSON null
    assert eps[2][1]["scene"] == "hall"

    # Foxglove needs jsonschema-typed schemas and json-encoded channels
    with open(paths[0], "rb") as fh:
        summary = make_reader(fh).get_summary()
    assert {c.message_encoding for c in summary.channels.values()} == {"json"}
    assert {s.encoding for s in summary.schemas.values()} == {"jsonschema"}
    topics = {c.topic for p in paths for c in make_reader(open(p, "rb")).get_summary().channels.values()}
    assert {TOPIC_SCENE, TOPIC_EPISODE, TOPIC_METRICS} <= topics

    out = tmp_path / "png"
    assert saavn_main(["episodes", "render", str(run), "--out", str(out), "--limit", "2"]) == 0
    pngs = sorted(out.glob("*.png"))
    assert len(pngs) == 2 and all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in pngs)
    import matplotlib.image as mpimg
    img = mpimg.imread(pngs[0])[..., :3]
    # the agent path is drawn in the time colour map (early steps dark violet, late ones green-yellow)
    from matplotlib import colormaps
    early, late = (np.array(colormaps["viridis"](t)[:3]) for t in (0.1, 0.9))
    for colour in (early, late):
        assert (np.abs(img - colour).sum(-1) < 0.15).sum() > 20
    assert saavn_main(["episodes", "render", str(run), "--env", "clean"]) == 0
    assert len(list((run / "renders").glob("*clean*.png"))) == 1
    assert "trajectory map(s) written" in capsys.readouterr().out


def test_render_errors_are_one_line(tmp_path, capsys):
    assert saavn_main(["episodes", "render", str(tmp_path / "nope")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert saavn_main(["episodes", "render", str(tmp_path)]) == 2
    assert "no .mcap recordings" in capsys.readouterr().err
    (tmp_path / "bad.mcap").write_bytes(b"not an mcap file")
    assert saavn_main(["episodes", "render", str(tmp_path)]) == 2
    assert "recording" in capsys.readouterr().err


def test_scene_mismatch_is_refused(tmp_path):
    scene, other = make_scene("a"), make_scene("b")
    with Recorder(tmp_path, "x") as rec, pytest.raises(ValueError):
        rec.write_episode(walk(scene, [STOP]), other)


def test_a_restarted_writer_never_overwrites_and_salvages_a_killed_writers_file(tmp_path):
    """A service killed mid-run leaves a hidden partial file: the next Recorder of that name makes it a complete
    recording with every message written before the kill, and itself starts a new segment."""
    import os
    import signal
    import subprocess
    import sys

    from saavn_common.bus.recording import Recorder, find_recordings, read_messages

    with Recorder(tmp_path, "learner") as r:
        for i in range(3):
            r.write_metrics({"version": i})
    code = ("import os, signal, sys; from saavn_common.bus.recording import Recorder\n"
            "r = Recorder(sys.argv[1], 'learner')\n"
            "[r.write_metrics({'version': 100 + i}) for i in range(40)]\n"
            "os.kill(os.getpid(), signal.SIGKILL)\n")
    p = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True)
    assert p.returncode == -signal.SIGKILL
    assert any(f.name.endswith(".partial") for f in tmp_path.iterdir())
    with Recorder(tmp_path, "learner") as r:
        r.write_metrics({"version": 200})
    files = find_recordings(tmp_path)
    assert [f.name for f in files] == ["learner-0000.mcap", "learner-0001.mcap", "learner-0002.mcap"]
    got = [[m["version"] for _, _, m in read_messages([f])] for f in files]
    assert got == [[0, 1, 2], [100 + i for i in range(40)], [200]]
    assert not [f for f in os.listdir(tmp_path) if f.startswith(".")]
