"""Episodes in the SoundSpaces 1.0 format with the original filters (geodesic > 4 steps, geodesic/euclid > 1.1)."""

from __future__ import annotations

import math
from collections import deque

import networkx as nx
import numpy as np

from .floorplan import FloorPlan, sim_position

MIN_STEPS = 4
MIN_RATIO = 1.1
SPLIT_KIND = {"train_telephone": "train", "val_telephone": "val", "test_telephone": "test",
              "train_multiple": "train", "val_multiple": "val", "test_multiple_unheard": "test"}


def scene_id(dataset: str, scene: str) -> str:
    return f"{scene}/habitat/mesh_semantic.ply" if dataset == "replica" else f"{scene}/{scene}.glb"


def valid_pairs(plan: FloorPlan, graph: nx.Graph) -> tuple[list[tuple[int, int]], dict]:
    steps = dict(nx.all_pairs_shortest_path_length(graph))
    pairs = []
    for a in sorted(graph.nodes):
        for b, s in sorted(steps[a].items()):
            if s <= MIN_STEPS:
                continue
            euclid = float(np.linalg.norm(plan.nodes[a] - plan.nodes[b]))
            if s * plan.grid / euclid > MIN_RATIO:
                pairs.append((a, b))
    return pairs, steps


def _forward_table(plan: FloorPlan, graph: nx.Graph) -> dict[tuple[int, int], int]:
    """(node, theta) -> node after MOVE_FORWARD, by the SoundSpaces rule on simulator-frame positions."""
    table = {}
    for n in graph.nodes:
        x0, _, z0 = sim_position(plan, n)
        for m in graph.neighbors(n):
            x1, _, z1 = sim_position(plan, m)
            ang = round(math.degrees(math.atan2(z1 - z0, x1 - x0))) % 360
            theta = (270 - ang) % 360
            table[(n, theta)] = m
    return table


def min_actions(forward: dict, start: int, theta: int, goal: int) -> int:
    """Fewest actions (forward/turns) to reach the goal, plus the final STOP."""
    seen = {(start, theta)}
    q = deque([(start, theta, 0)])
    while q:
        n, th, d = q.popleft()
        if n == goal:
            return d + 1
        for nxt in ((forward.get((n, th), n), th), (n, (th + 90) % 360), (n, (th - 90) % 360)):
            if nxt not in seen:
                seen.add(nxt)
                q.append((nxt[0], nxt[1], d + 1))
    return -1


def make_episodes(plan: FloorPlan, graph: nx.Graph, dataset: str, scene: str, pairs: list[tuple[int, int]],
                  steps: dict, count: int, sounds: list[str], rng: np.random.Generator,
                  distinct: bool = False) -> list[dict]:
    if not pairs or count <= 0:
        return []
    forward = _forward_table(plan, graph)
    episodes = []
    # training episodes may repeat a pair when a house has fewer pairs than episodes; evaluation episodes never do
    # (an evaluation cell must not replay an episode): a val/test split gets at most one episode per pair
    if distinct:
        count = min(count, len(pairs))
    picks = rng.choice(len(pairs), size=count, replace=len(pairs) < count)
    for i, p in enumerate(picks.tolist()):
        a, b = pairs[p]
        theta = int(rng.choice([0, 90, 180, 270]))
        half = math.radians(theta) / 2.0
        sound = str(sounds[int(rng.integers(len(sounds)))])
        episodes.append({
            "episode_id": str(i),
            "scene_id": scene_id(dataset, scene),
            "start_position": list(sim_position(plan, a)),
            "start_rotation": [0.0, round(math.sin(half), 6), 0.0, round(math.cos(half), 6)],
            "info": {"geodesic_distance": float(steps[a][b] * plan.grid),
                     "num_action": min_actions(forward, a, theta, b), "sound": sound},
            "goals": [{"position": list(sim_position(plan, b)), "radius": 1e-05}],
            "start_room": None,
            "shortest_paths": None,
        })
    return episodes


def split_pairs(pairs: list, rng: np.random.Generator, reuse: bool) -> dict[str, list]:
    """Pair pools per split kind; a scene reused by every split gets disjoint start/goal pools (70/15/15)."""
    if not reuse:
        return {"train": pairs, "val": pairs, "test": pairs}
    order = rng.permutation(len(pairs))
    n_val = max(1, int(0.15 * len(pairs)))
    val = [pairs[i] for i in order[:n_val]]
    test = [pairs[i] for i in order[n_val:2 * n_val]]
    train = [pairs[i] for i in order[2 * n_val:]]
    return {"train": train, "val": val, "test": test}
