"""Learner-only throughput: samples/s of the joint PPO update (agent + attacker, default-size networks) on
synthetic time-major batches — the ceiling the distributed system is measured against.

    .venv/bin/python bench/learner_step.py [--T 150] [--B 4] [--reps 3] [--device auto] [--dataset both]

Prints the machine, then per (device, dataset) the median seconds per update (epochs × minibatches optimiser steps)
and samples/s = T·B / median (rollout samples consumed per second) and optimiser-sample rate = epochs·T·B / median.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))  # bench/: machine_info
from machine_info import describe  # noqa: E402

from saavn_common.rl.config import ModelConfig, PPOConfig  # noqa: E402
from saavn_common.rl.networks import AgentNet, AttackerPolicy, count_parameters  # noqa: E402
from saavn_common.rl.ppo import PPOLearner, with_advantages  # noqa: E402
from saavn_common.rl.trajectory import Batch  # noqa: E402

DATASETS = {
    "replica": {"depth": (128, 128, 1), "spectrogram": (65, 69, 2)},
    "mp3d": {"depth": (64, 64, 1), "spectrogram": (65, 26, 2)},   # the tiny preset's sensor sizes
}


def machine() -> str:
    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "none"
    return f"{describe()} | torch {torch.__version__} threads {torch.get_num_threads()} | GPU {gpu}"


def synthetic_batch(shapes: dict, T: int, B: int, cats: int, hidden: int, device: torch.device) -> Batch:
    g = torch.Generator().manual_seed(0)
    obs = {k: torch.rand(T, B, *s, generator=g) for k, s in shapes.items()}
    masks = (torch.rand(T, B, generator=g) > 0.01).float()
    z = torch.zeros
    batch = Batch(obs=obs, masks=masks, rewards=torch.randn(T, B, generator=g), dones=masks == 0,
                  agent_hidden0=z(B, hidden), agent_action=torch.randint(0, 4, (T, B), generator=g),
                  agent_logp=torch.full((T, B), -np.log(4)), agent_value=torch.randn(T, B, generator=g),
                  agent_bootstrap=z(B), attacker_hidden0=z(B, 1, hidden),
                  attacker_action=torch.stack([torch.randint(0, n, (T, B, 1), generator=g) for n in (4, 11, cats)], -1),
                  attacker_prev_action=torch.randint(0, 4, (T, B, 1, 3), generator=g),
                  attacker_logp=torch.full((T, B, 1, 3), -2.0), attacker_value=torch.randn(T, B, 1, 3, generator=g),
                  attacker_bootstrap=z(B, 1, 3), attacker_learned=torch.ones(1, 3, dtype=torch.bool))
    return batch.to(device)


def run(device: torch.device, dataset: str, T: int, B: int, reps: int, cats: int) -> float:
    """Time ``reps`` updates (after a warm-up) and print them; returns the samples/s (T·B / median)."""
    shapes = DATASETS[dataset]
    spec = {k: (s, np.float32) for k, s in shapes.items()}
    cfg = ModelConfig()
    torch.manual_seed(0)
    agent = AgentNet(spec, cfg).to(device)
    attacker = AttackerPolicy(spec, cfg, {"pos": 4, "vol": 11, "cat": cats}).to(device)
    ppo = PPOConfig()
    learner = PPOLearner(agent, attacker, ppo)
    batch = with_advantages(synthetic_batch(shapes, T, B, cats, cfg.hidden_size, device), ppo)
    learner.update(batch)  # warm-up (allocator, cuDNN autotune)
    times = []
    for _ in range(reps):
        if device.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        learner.update(batch)
        if device.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    med = statistics.median(times)
    print(f"{device.type:4s} {dataset:7s} agent {count_parameters(agent) / 1e6:.2f} M + attacker "
          f"{count_parameters(attacker) / 1e6:.2f} M params | T={T} B={B} epochs={ppo.epochs} "
          f"minibatches={ppo.num_minibatches} | median {med:.3f} s/update (min {min(times):.3f}, n={reps}) | "
          f"{T * B / med:,.0f} samples/s | {ppo.epochs * T * B / med:,.0f} optimiser-samples/s")
    return T * B / med


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--T", type=int, default=150)
    ap.add_argument("--B", type=int, default=None, help="sequences per batch (default 4 on CPU, 32 on CUDA)")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--cats", type=int, default=101, help="sound-bank size (category head)")
    ap.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda", "both"])
    ap.add_argument("--dataset", default="both", choices=["replica", "mp3d", "both"])
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print("machine:", machine())
    cuda = torch.cuda.is_available()
    devices = {"auto": ["cuda" if cuda else "cpu"], "cpu": ["cpu"], "cuda": ["cuda"],
               "both": ["cpu", "cuda"] if cuda else ["cpu"]}[args.device]
    for dev in devices:
        if dev == "cuda":
            torch.backends.cudnn.benchmark = True
        for ds in (["replica", "mp3d"] if args.dataset == "both" else [args.dataset]):
            B = args.B or (32 if dev == "cuda" else 4)
            run(torch.device(dev), ds, args.T, B, args.reps, args.cats)


if __name__ == "__main__":
    main()
