"""Does a trained agent still hear? The audio embedding's live units and the GRU's use of audio vs vision.

For each checkpoint: the agent plays ``--steps`` vector steps of ``--split`` (clean, sampled actions) and on the
observations it saw this prints

* live units: audio / visual embedding units that fire on at least one observation (a dead ReLU unit never
  comes back: 0 live audio units is a deaf agent);
* GRU input use: Σ_j ‖W_ih[:, j]‖ · std(x_j) over the audio and the visual part of the fused embedding x.

``--init-seeds`` instead builds fresh nets (the checkpoint's config, ``--set`` overrides) for each seed and
prints the spread of the audio CNN's pre-ReLU output over random-walk spectrograms: the per-unit std is how much
the audio features vary at init (seeds whose features hardly vary are the ones that went deaf on data/heldout).

    python bench/audio_units.py runs/heldout/avn-sync-s1/checkpoint.pt --data-root data/heldout
    python bench/audio_units.py runs/heldout/avn-sync-s1/checkpoint.pt --data-root data/heldout \
        --init-seeds 0 1 2 3 --set model.audio_shift=4.6 --set model.audio_scale=0.4
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from saavn_common.errors import ConfigError, UserError  # noqa: E402


def _walk_spectrograms(venv, steps: int, seed: int) -> torch.Tensor:
    """(steps·K, F, T, C) spectrograms seen on a uniform random walk."""
    rng = np.random.default_rng(seed)
    obs, out = venv.reset(), []
    for _ in range(steps):
        out.append(torch.from_numpy(obs["spectrogram"]).clone())
        obs = venv.step(rng.integers(1, 4, size=venv.num_envs))[0]  # no stop: the walk keeps going
    return torch.cat(out)


def checkpoint_row(path: Path, data_root: Path, split: str, steps: int, num_envs: int) -> str:
    from saavn_common.data.loader import SoundSpacesData
    from saavn_common.evaluation import envs as envmod
    from saavn_common.evaluation.rollouts import spread_source
    from saavn_common.evaluation.tool import build_agent, load_source
    from saavn_common.env.vector import VectorEnv
    from saavn_common.rl.actor import RolloutActor

    dev = torch.device("cpu")
    src = load_source(path, dev)
    data = SoundSpacesData(data_root, src.cfg.dataset)
    agent = build_agent(src, data, split, dev)
    cfg, _ = envmod.protocol_env("clean", src.cfg.env, 0)
    venv = VectorEnv(spread_source(data, split, 8 * num_envs), None, num_envs,
                     dataclasses.replace(cfg, episode_order="sequential"), seed=0)
    actor = RolloutActor(venv, agent, None, dev)
    actor.restart()
    feats = []
    with torch.no_grad():
        for _ in range(steps):
            feats.append(agent.encoder(actor.obs))
            actor.step(False)
    venv.close()
    x = torch.cat(feats)
    vs = agent.cfg.visual_size if agent.encoder.visual is not None else 0
    use = agent.core.gru.weight_ih_l0.detach().norm(dim=0) * x.std(dim=0)
    live = (x > 0).any(dim=0)
    return (f"{str(path):<58} {src.steps:>8} {int(live[vs:].sum()):>3}/{x.shape[1] - vs:<3} "
            f"{int(live[:vs].sum()):>3}/{vs:<3} {float(use[vs:].sum()):>8.1f} {float(use[:vs].sum()):>8.1f}")


def init_rows(path: Path, data_root: Path, sets: list[str], seeds: list[int]) -> list[str]:
    from saavn_common.config import apply_overrides, from_dict, to_dict
    from saavn_common.data.loader import SoundSpacesData
    from saavn_common.evaluation.tool import load_source
    from saavn_common.rl.parts import RunParts

    src = load_source(path, torch.device("cpu"))
    cfg = from_dict(type(src.cfg), apply_overrides(to_dict(src.cfg), sets))
    data = SoundSpacesData(data_root, cfg.dataset)
    walk = RunParts.build(cfg, data, torch.device("cpu"), num_envs=8, seed=0)
    spec = _walk_spectrograms(walk.venv, 100, 0)
    walk.close_env()
    rows = [f"spectrogram over {spec.shape[0]} random-walk steps: mean {float(spec.mean()):.2f}, "
            f"std {float(spec.std()):.2f}; audio CNN input (x - {cfg.model.audio_shift}) * {cfg.model.audio_scale}"]
    for seed in seeds:
        torch.manual_seed(seed)  # as the learner seeds its nets (cfg.seed)
        parts = RunParts.build(dataclasses.replace(cfg, seed=seed), data, torch.device("cpu"), num_envs=1)
        parts.close_env()
        audio = parts.agent.encoder.audio
        with torch.no_grad():
            pre = audio.cnn[:-1]((spec.permute(0, 3, 1, 2) - audio.shift) * audio.scale)
        rows.append(f"seed {seed}: pre-ReLU per-unit std {float(pre.std(dim=0).mean()):.4f}, "
                    f"units never firing {int((pre.max(dim=0).values <= 0).sum())}/{pre.shape[1]}")
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoints", nargs="+", type=Path)
    ap.add_argument("--data-root", type=Path, required=True)
    ap.add_argument("--split", default="val_telephone")
    ap.add_argument("--steps", type=int, default=150, help="vector steps played per checkpoint")
    ap.add_argument("--num-envs", type=int, default=8)
    ap.add_argument("--init-seeds", type=int, nargs="*", default=None)
    ap.add_argument("--set", action="append", default=[], dest="sets", metavar="KEY=VALUE")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    try:
        if args.init_seeds is not None:
            print("\n".join(init_rows(args.checkpoints[0], args.data_root, args.sets, args.init_seeds)))
            return 0
        print(f"{'checkpoint':<58} {'steps':>8} {'audio':>7} {'visual':>7} {'GRU use: audio':>8} {'visual':>8}")
        for p in args.checkpoints:
            print(checkpoint_row(p, args.data_root, args.split, args.steps, args.num_envs), flush=True)
    except (UserError, ConfigError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
