"""MCAP recordings of a run (JSON channels that Foxglove opens) and top-down trajectory maps rendered from them.

Topics (message encoding ``json``, schema encoding ``jsonschema``):

| topic            | one message per                | content                                                     |
|------------------|--------------------------------|-------------------------------------------------------------|
| ``/train/metrics`` | PPO update                   | version, steps, losses, KL, clip fraction, entropies, ...    |
| ``/eval``          | evaluation of one env/version | EvalResult fields                                            |
| ``/scene``         | scene, once per file before its first episode | node ids, xyz positions, edges, grid size     |
| ``/episode``       | sampled full episode          | agent/attacker poses per step, actions, volumes, categories, rewards, metrics |

Because every file carries the scenes its episodes need, ``saavn episodes render RUN_DIR`` works without the
data root. A file is written as ``.<name>.partial`` and renamed to ``<name>`` on close, so readers only ever see
complete files; long runs roll to a new segment every ``max_messages`` messages.
"""

from __future__ import annotations

import io
import json
import logging
import math
import os
import re
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping, Sequence

import numpy as np
from mcap.reader import make_reader
from mcap.records import Channel as McapChannel, Message as McapMessage, Schema as McapSchema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from ..atomic import atomic_write_bytes
from ..errors import DataError, UserError

log = logging.getLogger(__name__)

TOPIC_METRICS = "/train/metrics"
TOPIC_EVAL = "/eval"
TOPIC_SCENE = "/scene"
TOPIC_EPISODE = "/episode"

_XYZ = {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3}
SCHEMAS: dict[str, tuple[str, dict]] = {
    TOPIC_METRICS: ("saavn.TrainMetrics", {"type": "object", "properties": {
        "version": {"type": "integer"}, "steps": {"type": "integer"}, "update_seconds": {"type": "number"}}}),
    TOPIC_EVAL: ("saavn.EvalResult", {"type": "object", "properties": {
        "policy_version": {"type": "integer"}, "env": {"type": "string"}, "split": {"type": "string"},
        "metrics": {"type": "object"}}}),
    TOPIC_SCENE: ("saavn.Scene", {"type": "object", "properties": {
        "scene": {"type": "string"}, "nodes": {"type": "array", "items": {"type": "integer"}},
        "positions": {"type": "array", "items": _XYZ},
        "edges": {"type": "array", "items": {"type": "array", "items": {"type": "integer"}}},
        "grid_size": {"type": "number"}}}),
    TOPIC_EPISODE: ("saavn.Episode", {"type": "object", "properties": {
        "episode_id": {"type": "string"}, "scene": {"type": "string"}, "env": {"type": "string"},
        "policy_version": {"type": "integer"}, "goal_position": _XYZ,
        "agent": {"type": "object", "properties": {"nodes": {"type": "array"}, "positions": {"type": "array"},
                                                   "thetas": {"type": "array"}}},
        "actions": {"type": "array", "items": {"type": "integer"}},
        "attackers": {"type": "array"}, "rewards": {"type": "array", "items": {"type": "number"}},
        "metrics": {"type": "object"}}}),
}


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None  # JSON has no NaN; Foxglove shows null as a gap
    return x


# --------------------------------------------------------------------------------------------- records

def scene_record(scene: Any, grid_size: float | None = None) -> dict[str, Any]:
    """The ``/scene`` message of a data-layer Scene (``.name``, ``.nodes``, ``.positions``, ``.graph``)."""
    nodes = [int(n) for n in scene.nodes]
    return {"scene": str(scene.name), "nodes": nodes,
            "positions": [[float(v) for v in scene.positions[n]] for n in nodes],
            "edges": sorted([int(min(a, b)), int(max(a, b))] for a, b in scene.graph.edges()),
            "grid_size": float(grid_size) if grid_size is not None else None}


@dataclass
class AttackerTrack:
    nodes: list[int] = field(default_factory=list)
    positions: list[list[float]] = field(default_factory=list)
    thetas: list[int] = field(default_factory=list)
    volumes: list[int] = field(default_factory=list)      # volume index per step
    categories: list[int] = field(default_factory=list)   # sound-bank index per step
    actions: list[list[int]] = field(default_factory=list)  # applied (pos, vol, cat) per step


@dataclass
class EpisodeRecord:
    """One full episode: poses have steps+1 entries (start included), actions/rewards have steps entries."""

    episode_id: str
    scene: str
    goal_node: int
    goal_position: list[float]
    env: str = "train"
    split: str = ""
    policy_version: int = -1
    sound: str = ""
    agent: dict[str, list] = field(default_factory=lambda: {"nodes": [], "positions": [], "thetas": []})
    actions: list[int] = field(default_factory=list)
    attackers: list[dict[str, list]] = field(default_factory=list)
    rewards: list[float] = field(default_factory=list)
    metrics: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "EpisodeRecord":
        try:
            return cls(**{k: d[k] for k in cls.__dataclass_fields__ if k in d})
        except TypeError as exc:
            raise DataError(f"episode record is missing fields: {exc}") from None


class EpisodeTrace:
    """Builds an EpisodeRecord step by step from node ids; positions come from the scene."""

    def __init__(self, scene: Any, episode_id: str, goal_node: int, *, env: str = "train", split: str = "",
                 policy_version: int = -1, sound: str = "", num_attackers: int = 0) -> None:
        self.scene = scene
        self.rec = EpisodeRecord(episode_id=str(episode_id), scene=str(scene.name), goal_node=int(goal_node),
                                 goal_position=self._pos(goal_node), env=env, split=split,
                                 policy_version=int(policy_version), sound=sound)
        self.rec.attackers = [asdict(AttackerTrack()) for _ in range(num_attackers)]

    def _pos(self, node: int) -> list[float]:
        return [float(v) for v in self.scene.positions[int(node)]]

    def pose(self, agent_node: int, agent_theta: int, attackers: np.ndarray | Sequence = ()) -> None:
        """Record the current poses; ``attackers`` rows are (node, theta, volume index, category index)."""
        a = self.rec.agent
        a["nodes"].append(int(agent_node))
        a["positions"].append(self._pos(agent_node))
        a["thetas"].append(int(agent_theta))
        for track, row in zip(self.rec.attackers, np.asarray(attackers, dtype=np.int64).reshape(-1, 4)):
            track["nodes"].append(int(row[0]))
            track["positions"].append(self._pos(row[0]))
            track["thetas"].append(int(row[1]))
            track["volumes"].append(int(row[2]))
            track["categories"].append(int(row[3]))

    def step(self, action: int, reward: float, attacker_applied: np.ndarray | Sequence = ()) -> None:
        self.rec.actions.append(int(action))
        self.rec.rewards.append(float(reward))
        for track, row in zip(self.rec.attackers, np.asarray(attacker_applied, dtype=np.int64).reshape(-1, 3)):
            track["actions"].append([int(v) for v in row])

    def finish(self, metrics: Mapping[str, Any] | None = None) -> EpisodeRecord:
        self.rec.metrics = dict(metrics or {})
        return self.rec


# --------------------------------------------------------------------------------------------- writer

class Recorder:
    """Append-only MCAP writer for one service. Thread-compatible, not thread-safe: call from one thread.

    Never overwrites: a new Recorder (a restarted service) starts at the next free segment number, and first turns
    the hidden partial file of a writer that was killed into a complete recording (``salvage_partial``). By default
    every message closes its own chunk and is flushed to the OS, so a ``kill -9`` loses nothing already written
    (a service records one message per update or evaluation: the per-chunk overhead does not matter)."""

    def __init__(self, directory: str | os.PathLike, name: str, *, max_messages: int = 20_000,
                 chunk_bytes: int = 1) -> None:
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.name = name
        self.max_messages = max_messages
        self.chunk_bytes = chunk_bytes
        pat = re.compile(rf"^\.?{re.escape(name)}-(\d{{4,}})\.mcap(\.partial)?$")
        used = []
        for p in self.directory.iterdir():
            m = pat.match(p.name)
            if m:
                used.append(int(m.group(1)))
                if m.group(2):
                    salvage_partial(p, self.directory / f"{name}-{m.group(1)}.mcap")
        self.segment = max(used) + 1 if used else 0
        self.paths: list[Path] = []
        self._open()

    def _open(self) -> None:
        self.path = self.directory / f"{self.name}-{self.segment:04d}.mcap"
        self._partial = self.directory / f".{self.path.name}.partial"
        self._fh = open(self._partial, "wb")
        self._writer = Writer(self._fh, chunk_size=self.chunk_bytes, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library="saavn")
        self._channels: dict[str, int] = {}
        self._scenes: set[str] = set()
        self._count = 0

    def _channel(self, topic: str) -> int:
        if topic not in self._channels:
            name, schema = SCHEMAS[topic]
            sid = self._writer.register_schema(name=name, encoding="jsonschema", data=json.dumps(schema).encode())
            self._channels[topic] = self._writer.register_channel(topic=topic, message_encoding="json", schema_id=sid)
        return self._channels[topic]

    def write(self, topic: str, message: Mapping[str, Any], log_time_ns: int | None = None) -> None:
        if self._count >= self.max_messages and topic != TOPIC_SCENE:
            self._roll()
        t = time.time_ns() if log_time_ns is None else int(log_time_ns)
        data = json.dumps(_jsonable(dict(message)), allow_nan=False, separators=(",", ":")).encode()
        self._writer.add_message(self._channel(topic), log_time=t, data=data, publish_time=t, sequence=self._count)
        self._fh.flush()  # whole chunks reach the OS at once: a killed process leaves them in the partial file
        self._count += 1

    def write_metrics(self, metrics: Mapping[str, Any]) -> None:
        self.write(TOPIC_METRICS, metrics)

    def write_eval(self, result: Mapping[str, Any]) -> None:
        self.write(TOPIC_EVAL, result)

    def write_episode(self, episode: EpisodeRecord, scene: Any | Mapping[str, Any]) -> None:
        """Write the episode, preceded by its scene if this file does not hold that scene yet."""
        if self._count >= self.max_messages:
            self._roll()
        sc = scene if isinstance(scene, Mapping) else scene_record(scene)
        if sc["scene"] != episode.scene:
            raise ValueError(f"episode of scene {episode.scene!r} written with scene {sc['scene']!r}")
        if episode.scene not in self._scenes:
            self.write(TOPIC_SCENE, sc)
            self._scenes.add(episode.scene)
        self.write(TOPIC_EPISODE, asdict(episode))

    def _finish(self) -> None:
        self._writer.finish()
        self._fh.flush()
        os.fsync(self._fh.fileno())
        self._fh.close()
        os.replace(self._partial, self.path)
        self.paths.append(self.path)

    def _roll(self) -> None:
        self._finish()
        self.segment += 1
        self._open()

    def close(self) -> None:
        if not self._fh.closed:
            self._finish()

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def salvage_partial(partial: Path, dest: Path) -> int:
    """Rewrite the complete records of a killed writer's partial MCAP file into ``dest`` (atomically), then remove
    the partial. Returns the messages kept; an unreadable partial is left as it is (hidden, skipped by readers)."""
    kept = 0
    tmp = dest.with_name(f".{dest.name}.salvage")
    try:
        with open(partial, "rb") as src, open(tmp, "wb") as out:
            writer = Writer(out, compression=CompressionType.ZSTD)
            writer.start(profile="", library="saavn (salvaged)")
            schemas: dict[int, int] = {}
            channels: dict[int, int] = {}
            try:
                for rec in StreamReader(src, skip_magic=False).records:  # chunks are decompressed into records
                    if isinstance(rec, McapSchema) and rec.id not in schemas:
                        schemas[rec.id] = writer.register_schema(rec.name, rec.encoding, rec.data)
                    elif isinstance(rec, McapChannel) and rec.id not in channels:
                        channels[rec.id] = writer.register_channel(rec.topic, rec.message_encoding,
                                                                   schemas.get(rec.schema_id, 0))
                    elif isinstance(rec, McapMessage) and rec.channel_id in channels:
                        writer.add_message(channels[rec.channel_id], rec.log_time, rec.data, rec.publish_time,
                                           rec.sequence)
                        kept += 1
            except Exception:  # the truncated tail of a killed writer: keep what came before it
                pass
            writer.finish()
            out.flush()
            os.fsync(out.fileno())
        if kept and not dest.exists():
            os.replace(tmp, dest)
            partial.unlink()
        else:
            tmp.unlink()
            if not kept:
                partial.unlink()  # a header and nothing else
    except OSError:
        tmp.unlink(missing_ok=True)
    return kept


# --------------------------------------------------------------------------------------------- reader

def find_recordings(run_dir: str | os.PathLike) -> list[Path]:
    root = Path(run_dir)
    if not root.exists():
        raise UserError(f"run directory {root} does not exist")
    if root.is_file():
        return [root]
    return sorted(p for p in root.rglob("*.mcap") if not p.name.startswith("."))


def read_messages(paths: Iterable[str | os.PathLike], topics: Sequence[str] | None = None
                  ) -> Iterator[tuple[str, int, dict[str, Any]]]:
    """(topic, log_time_ns, message) of complete recordings, in file order then log-time order."""
    for path in paths:
        try:
            with open(path, "rb") as fh:
                reader = make_reader(fh)
                for _schema, channel, message in reader.iter_messages(topics=topics):
                    yield channel.topic, message.log_time, json.loads(message.data)
        except (OSError, ValueError, KeyError) as exc:
            raise DataError(f"cannot read recording {path}: {exc}") from None
        except Exception as exc:  # mcap raises its own error types for corrupt files
            raise DataError(f"corrupt recording {path}: {type(exc).__name__}: {exc}") from None


def read_episodes(run_dir: str | os.PathLike) -> Iterator[tuple[EpisodeRecord, dict[str, Any]]]:
    """(episode, its scene record) for every recorded episode under ``run_dir``."""
    for path in find_recordings(run_dir):
        scenes: dict[str, dict[str, Any]] = {}
        for topic, _t, msg in read_messages([path], [TOPIC_SCENE, TOPIC_EPISODE]):
            if topic == TOPIC_SCENE:
                scenes[msg["scene"]] = msg
                continue
            ep = EpisodeRecord.from_dict(msg)
            if ep.scene not in scenes:
                raise DataError(f"{path}: episode {ep.episode_id} refers to scene {ep.scene!r} not recorded before it")
            yield ep, scenes[ep.scene]


# --------------------------------------------------------------------------------------------- render



def draw_episode(ax: Any, ep: EpisodeRecord, scene: Mapping[str, Any]) -> None:
    """Top-down map on ``ax`` (x right, z down as in SoundSpaces maps): occupancy and walls from the scene graph,
    the agent's path coloured by time, attacker positions sized by volume, goal (``episode_map.draw_map``; also
    used by ``saavn report`` for clean vs attacked side by side)."""
    from ..episode_map import draw_map

    draw_map(ax, ep, scene)
    ax.set_title(f"{ep.scene} ep {ep.episode_id} [{ax.get_title()}] v{ep.policy_version}", fontsize=9)


def render_episode(ep: EpisodeRecord, scene: Mapping[str, Any], path: str | os.PathLike, dpi: int = 120) -> Path:
    """One episode's top-down map (:func:`draw_episode`) as a PNG, written atomically."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 6))
    try:
        draw_episode(ax, ep, scene)
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    finally:
        plt.close(fig)
    out = Path(path)
    atomic_write_bytes(out, buf.getvalue())
    return out


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)[:80]


def render_run(run_dir: str | os.PathLike, out_dir: str | os.PathLike | None = None, *, limit: int | None = None,
               env: str | None = None, episode_id: str | None = None) -> list[Path]:
    """Render recorded episodes of a run to ``out_dir`` (default ``RUN_DIR/renders``); returns the PNG paths."""
    run_dir = Path(run_dir)
    if not find_recordings(run_dir):
        raise UserError(f"no .mcap recordings under {run_dir}")
    out = Path(out_dir) if out_dir is not None else (run_dir if run_dir.is_dir() else run_dir.parent) / "renders"
    written: list[Path] = []
    for n, (ep, scene) in enumerate(read_episodes(run_dir)):
        if env is not None and ep.env != env or episode_id is not None and ep.episode_id != episode_id:
            continue
        name = f"{len(written):04d}_{_safe(ep.env)}_v{ep.policy_version}_{_safe(ep.scene)}_{_safe(ep.episode_id)}.png"
        written.append(render_episode(ep, scene, out / name))
        if limit is not None and len(written) >= limit:
            break
    if not written:
        raise UserError(f"no recorded episodes under {run_dir} match the selection")
    return written
