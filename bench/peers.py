"""saavn against the library a user would pick instead, on saavn's own environment, back to back in one run
(issue 25): the same AudioGoal env (agent alone: AVN, no attacker) of one training preset (tiny by default, or the
held-out benchmark: ``--preset heldout``), the same observation encoders, the same env-step budget and cores.

    python bench/peers.py --data-root data/tiny                    # throughput budget (minutes)
    python bench/peers.py --data-root data/tiny --steps 200000     # long enough for training SR 0.9
    python bench/peers.py --preset heldout --data-root data/heldout --steps 100000 --systems saavn-up,sb3-ppo

Systems:
* ``saavn local``: ``saavn train --local`` (LocalTrainer: VectorEnv, batched inference, joint PPO update), the
  tiny preset's nets (visual + audio CNN encoders, GRU core).
* ``saavn-up``: ``saavn up --workers 2`` (router, learner, two sim workers, mutual TLS, synchronous pacing: the
  distributed system on one machine; the evaluator idle), the same preset and nets; its steps/s and SR from the
  learner's log (SR over the learner's 50-episode window).
* ``saavn-up-vtrace``: the same, sampling beside the update (2 chunks per worker and version) with every chunk of an
  older version corrected by V-trace's truncated weights (``dist.stale_chunks=vtrace``).
* ``sb3-recurrent-ppo``: sb3-contrib's RecurrentPPO, the same encoder into one LSTM of the preset's hidden size
  shared by actor and critic (the closest a user gets to saavn's GRU agent in the SB3 family).
  Installed by this bench (``pip install sb3-contrib``) when missing.
* ``sb3 PPO``: Stable-Baselines3's PPO on ``SaavnGymEnv`` × the same env count in a DummyVecEnv, with saavn's own
  ``ObsEncoder`` (the same CNNs) as its features extractor and SB3's MLP heads; **no GRU** (SB3's PPO has no
  recurrent core; sb3-contrib's RecurrentPPO has an LSTM). Rollout length, epochs, minibatches, learning rate, γ, λ,
  clip and entropy coefficient are the preset's.
  Installed by this bench (``pip install stable-baselines3``) when missing: it is not a runtime dependency.
* ``sample-factory``: Sample Factory 2.1.1's APPO (rollout workers, a policy worker and the learner as separate
  processes, asynchronous) with saavn's ``ObsEncoder`` as its encoder and a GRU core of the preset's hidden size, 2
  rollout workers × 4 envs, the preset's rollout length and PPO settings (bench/peers_sf.py says what differs). It
  pins numpy<2 and gymnasium<1.0, so this bench makes it an interpreter of its own, ``.venv-peers/sample-factory``
  (numpy 1.26, gymnasium 0.29, the same torch), and runs it there; saavn's env runs unchanged on those versions.

For each: env steps/s (median over the run's updates), wall-clock until the training SR over the last 100
episodes first reaches 0.9 (or "not reached"), and test SR / SPL of the final policy on the same test episodes,
scored for every system through the gymnasium API by the same loop (``score_gym``). Prints the machine line, one
table, and ``ratio saavn / fastest peer: env steps/s X, time to SR 0.9 Y``.
"""

from __future__ import annotations

import argparse
import importlib
import re
import statistics
import subprocess
import sys
import tempfile
import time
from collections import deque
from datetime import datetime
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from machine_info import describe as machine_line  # noqa: E402
from saavn_common.data import SoundSpacesData  # noqa: E402
from saavn_common.env.gym_env import SaavnGymEnv  # noqa: E402
from saavn_common.env.metrics import aggregate  # noqa: E402
from saavn_common.run_config import build_config  # noqa: E402

SR_WINDOW, SR_TARGET = 100, 0.9
SYSTEMS = ("saavn-local", "saavn-up", "saavn-up-vtrace", "sb3-ppo", "sb3-recurrent-ppo", "sample-factory")
# saavn-up-vtrace: the same `saavn up`, sampling beside the update (2 chunks per worker and version) with every chunk
# of an older version V-trace-corrected (dist.stale_chunks=vtrace, rl/offpolicy.py): the lever issue 25 names
VTRACE = ["--set", "dist.worker_chunks_per_version=2", "--set", "dist.max_policy_lag=0",
          "--set", "dist.stale_chunks=vtrace"]


def ensure(module: str, pip_name: str):
    """Import ``module``, pip-installing ``pip_name`` first when it is missing (a bench-only peer library)."""
    try:
        return importlib.import_module(module)
    except ImportError:
        print(f"installing {pip_name} (bench only) ...", file=sys.stderr, flush=True)
        subprocess.run([sys.executable, "-m", "pip", "install", "-q", pip_name], check=True)
        importlib.invalidate_caches()  # the finders cached site-packages' listing before the install
        return importlib.import_module(module)


class Progress:
    """Update times, steps, and the running training SR of one system's run."""

    def __init__(self) -> None:
        self.t0 = time.perf_counter()
        self.marks: list[tuple[float, int]] = [(self.t0, 0)]
        self.successes: deque[float] = deque(maxlen=SR_WINDOW)
        self.t_sr: float | None = None

    def episode(self, success: float) -> None:
        self.successes.append(float(success))
        if (self.t_sr is None and len(self.successes) == SR_WINDOW
                and sum(self.successes) / SR_WINDOW >= SR_TARGET):
            self.t_sr = time.perf_counter() - self.t0

    def update(self, steps: int) -> None:
        self.marks.append((time.perf_counter(), steps))

    def median_sps(self) -> float:
        rates = [(s1 - s0) / (t1 - t0) for (t0, s0), (t1, s1) in zip(self.marks, self.marks[1:]) if t1 > t0]
        return statistics.median(rates) if rates else float("nan")


# --- scoring: every system's final policy through the gymnasium API, the same episodes -----------------------------
def score_gym(data, split: str, env_cfg, act, reset_policy, episodes: int, seed: int = 1) -> dict:
    """``episodes`` episodes of ``SaavnGymEnv(split)`` reset with seeds seed, seed+1, ...; ``act(obs) -> action``,
    ``reset_policy()`` at each episode start → aggregate metrics."""
    env = SaavnGymEnv(data, split, env_cfg, seed=seed)
    got = []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        reset_policy()
        while True:
            obs, _r, term, trunc, info = env.step(act(obs))
            if term or trunc:
                got.append(info["episode_metrics"])
                break
    return aggregate(got)


def run_saavn_local(data, cfg, steps: int, out: Path) -> tuple[Progress, dict]:
    from saavn_common.rl.train_local import LocalTrainer

    cfg.steps = steps
    trainer = LocalTrainer(data, cfg, out, threads=torch.get_num_threads())
    prog = Progress()
    append = trainer.log.append

    def on_row(row: dict) -> None:  # each PPO update's curve row: the update's time and steps
        append(row)
        prog.update(row["step"])
    trainer.log.append = on_row
    real_rollout = trainer.actor.rollout

    def rollout(storage):  # the episodes each rollout finished, in order, for the SR window
        episodes = real_rollout(storage)
        for e in episodes:
            prog.episode(e["success"])
        return episodes
    trainer.actor.rollout = rollout
    trainer.run()
    return prog, _recurrent_act(trainer.agent.eval())


def _recurrent_act(agent) -> dict:
    """``act`` / ``reset`` of a saavn AgentNet (GRU state carried across one episode's steps) for score_gym."""
    from saavn_common.rl.actor import act_agent

    state = {}

    def reset() -> None:
        state["h"] = agent.initial_hidden(1)
        state["m"] = torch.zeros(1)

    @torch.no_grad()
    def act(obs) -> int:
        o = {k: torch.from_numpy(np.asarray(v)[None]) for k, v in obs.items()}
        r = act_agent(agent, o, state["h"], state["m"])
        state["h"], state["m"] = r["hidden"], torch.ones(1)
        return int(r["action"][0])
    return {"act": act, "reset": reset}


LEARNER_LINE = re.compile(r"^(\S+ \S+) INFO saavn\.learner: v\d+ step (\d+)/\d+ .* SR (\S+) ")


def run_saavn_up(data, data_root: str, steps: int, seed: int, threads: int, out: Path, preset: str = "tiny",
                 pacing: list[str] | None = None) -> tuple[Progress, dict]:
    """``saavn up --preset PRESET --variant avn --workers 2`` (``pacing``: extra ``--set`` overrides) (router, learner, 2 sim workers over mutual TLS on this
    machine; the evaluator idle until the end) → Progress from the learner's log (each update's time and steps;
    its SR is the learner's 50-episode window) and the final checkpoint's policy."""
    from saavn_common.device import resolve_device
    from saavn_common.evaluation.tool import build_agent, load_source

    cmd = [sys.executable, "-m", "services.app.cli", "up", "--preset", preset, "--variant", "avn", "--workers", "2",
           "--steps", str(steps), "--seed", str(seed), "--out", str(out), "--data-root", data_root,
           "--eval-every", "1000000", "--eval-envs", "clean", "--no-final-eval", "--set", f"ppo.threads={threads}", *(pacing or [])]
    subprocess.run(cmd, cwd=ROOT, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    prog = Progress()
    prog.marks, first = [], None
    for line in (out / "logs" / "learner.log").read_text().splitlines():
        m = LEARNER_LINE.match(line)
        if not m:
            continue
        t = datetime.strptime(m[1], "%Y-%m-%d %H:%M:%S,%f").timestamp()
        first = t if first is None else first
        prog.marks.append((t, int(m[2])))
        if prog.t_sr is None and float(m[3]) >= SR_TARGET:
            prog.t_sr = t - first
    src = load_source(out / "checkpoint.pt", resolve_device("cpu"))
    return prog, _recurrent_act(build_agent(src, data, src.cfg.eval_split, resolve_device("cpu")))


def _sb3_model(data, cfg, seed: int, recurrent: bool):
    """SB3's PPO or sb3-contrib's RecurrentPPO on a DummyVecEnv of SaavnGymEnv, saavn's encoder, the preset's PPO."""
    sb3 = ensure("stable_baselines3", "stable-baselines3>=2.3")
    import gymnasium as gym
    from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
    from stable_baselines3.common.vec_env import DummyVecEnv

    from saavn_common.rl.networks import ObsEncoder

    probe = SaavnGymEnv(data, cfg.train_split, cfg.env, seed=seed)
    obs_spec = probe._env.obs_spec

    class SaavnEncoder(BaseFeaturesExtractor):
        """saavn's visual + audio CNNs (the same ``ObsEncoder`` as AgentNet's) as SB3's features extractor."""

        def __init__(self, space: gym.spaces.Dict) -> None:
            enc = ObsEncoder(obs_spec, cfg.model)
            super().__init__(space, enc.out_size)
            self.enc = enc

        def forward(self, obs):
            return self.enc(obs)

    def make(i: int):
        return lambda: SaavnGymEnv(data, cfg.train_split, cfg.env, seed=seed * 1000 + i)
    venv = DummyVecEnv([make(i) for i in range(cfg.num_envs)])
    p = cfg.ppo
    batch = p.num_steps * cfg.num_envs
    common = dict(n_steps=p.num_steps, batch_size=batch // p.num_minibatches, n_epochs=p.epochs, learning_rate=p.lr,
                  gamma=p.gamma, gae_lambda=p.gae_lambda, clip_range=p.clip, ent_coef=p.entropy_coef,
                  vf_coef=p.value_coef, max_grad_norm=p.max_grad_norm, seed=seed, device="cpu", verbose=0)
    kw = {"features_extractor_class": SaavnEncoder, "normalize_images": False, "share_features_extractor": True}
    if recurrent:
        algo = ensure("sb3_contrib", "sb3-contrib>=2.3").RecurrentPPO
        model = algo("MultiInputLstmPolicy", venv, **common, policy_kwargs={
            **kw, "lstm_hidden_size": cfg.model.hidden_size, "n_lstm_layers": 1, "shared_lstm": True,
            "enable_critic_lstm": False, "net_arch": []})
    else:
        model = sb3.PPO("MultiInputPolicy", venv, **common, policy_kwargs={**kw, "net_arch": [cfg.model.hidden_size]})
    return model


def run_sb3(data, cfg, steps: int, seed: int, recurrent: bool = False) -> tuple[Progress, dict]:
    """SB3's PPO (MLP heads on saavn's encoder, no recurrent core), or with ``recurrent`` sb3-contrib's
    RecurrentPPO: the same encoder into one LSTM of saavn's hidden size shared by actor and critic (saavn's agent
    has one GRU feeding both heads), sequences cut at episode starts as saavn's GRU unroll does."""
    ensure("stable_baselines3", "stable-baselines3>=2.3")  # before the first import from it: a fresh venv lacks it
    from stable_baselines3.common.callbacks import BaseCallback

    model = _sb3_model(data, cfg, seed, recurrent)
    prog = Progress()

    class Watch(BaseCallback):
        def _on_step(self) -> bool:
            for info in self.locals["infos"]:
                if "episode_metrics" in info:
                    prog.episode(info["episode_metrics"]["success"])
            return True

        def _on_rollout_end(self) -> None:
            prog.update(self.num_timesteps)

    model.learn(total_timesteps=steps, callback=Watch())
    state: dict = {}

    def reset() -> None:
        state.update(lstm=None, start=np.ones(1, dtype=bool))

    def act(obs) -> int:
        action, state["lstm"] = model.predict({k: np.asarray(v)[None] for k, v in obs.items()}, deterministic=False,
                                              **({"state": state["lstm"], "episode_start": state["start"]}
                                                 if recurrent else {}))
        state["start"] = np.zeros(1, dtype=bool)
        return int(action[0])
    return prog, {"act": act, "reset": reset}


SF_VENV = ROOT / ".venv-peers" / "sample-factory"
# Sample Factory 2.1.1 pins numpy<2 and gymnasium<1.0: its own interpreter, with saavn's other dependencies
SF_PINS = {"numpy": "numpy>=1.26,<2", "gymnasium": "gymnasium>=0.29,<1",
           "torch": f"torch=={torch.__version__.split('+')[0]}"}


def sf_packages() -> list[str]:
    """saavn's runtime dependencies (pyproject.toml) with Sample Factory's pins in place of numpy and gymnasium."""
    import tomllib

    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    name = re.compile(r"^[A-Za-z0-9_.-]+")
    return ["sample-factory==2.1.1", *SF_PINS.values(),
            *(d for d in deps if name.match(d).group(0).lower() not in SF_PINS)]


def sf_python() -> Path:
    """``.venv-peers/sample-factory/bin/python``, made (venv + pip install, a few minutes once) when missing."""
    py = SF_VENV / "bin" / "python"
    if not py.is_file() or subprocess.run([str(py), "-c", "import sample_factory"], capture_output=True).returncode:
        print(f"making {SF_VENV} for Sample Factory (numpy<2, gymnasium<1: bench only) ...", file=sys.stderr,
              flush=True)
        subprocess.run([sys.executable, "-m", "venv", str(SF_VENV)], check=True)
        subprocess.run([str(py), "-m", "pip", "install", "-q", *sf_packages()], check=True)
    return py


class Measured(Progress):
    """A peer that measured itself in another process (Sample Factory): its median steps/s and time to SR."""

    def __init__(self, sps: float, t_sr: float | None) -> None:
        super().__init__()
        self._sps, self.t_sr = sps, t_sr

    def median_sps(self) -> float:
        return self._sps


def run_sample_factory(data_root: str, steps: int, seed: int, episodes: int, out: Path,
                       preset: str = "tiny") -> tuple[Progress, dict]:
    """Sample Factory's APPO on SaavnGymEnv in its own interpreter (bench/peers_sf.py): its steps/s are the
    median of its own 10-second FPS reports, its time to SR 0.9 from every env's episode ends, and its test score
    from ``score_gym`` on the same episodes, run there with the trained actor-critic."""
    import json

    cmd = [str(sf_python()), str(ROOT / "bench" / "peers_sf.py"), "--data-root", data_root, "--steps", str(steps),
           "--seed", str(seed), "--test-episodes", str(episodes), "--out", str(out), "--preset", preset]
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    lines = [line for line in r.stdout.splitlines() if line.startswith("{")]
    if r.returncode or not lines:
        tail = (r.stderr or r.stdout).strip().splitlines()[-5:]
        raise SystemExit("error: Sample Factory run failed: " + " | ".join(tail))
    got = json.loads(lines[-1])
    return Measured(float(got["sps"]), got["t_sr"]), {"test": got["test"]}


def run_system(name: str, args: argparse.Namespace, data, cfg) -> tuple[Progress, dict] | None:
    """Train one system of ``--systems`` → (its Progress, its final policy); None when a peer failed (its row is
    left out, the rows already measured stay)."""
    if name == "saavn-local":
        with tempfile.TemporaryDirectory() as d:
            return run_saavn_local(data, build_config(args.preset, "avn", args.steps, [], args.seed, "cpu", None),
                                   args.steps, Path(d))
    if name in ("saavn-up", "saavn-up-vtrace"):
        with tempfile.TemporaryDirectory() as d:
            return run_saavn_up(data, args.data_root, args.steps, args.seed, args.threads, Path(d) / "run",
                                args.preset, VTRACE if name == "saavn-up-vtrace" else None)
    if name in ("sb3-ppo", "sb3-recurrent-ppo"):
        return run_sb3(data, cfg, args.steps, args.seed, recurrent=name == "sb3-recurrent-ppo")
    if name == "sample-factory":
        with tempfile.TemporaryDirectory() as d:
            try:
                return run_sample_factory(args.data_root, args.steps, args.seed, args.test_episodes, Path(d),
                                          args.preset)
            except SystemExit as exc:
                print(f"  {name}: {exc}", flush=True)
                return None
    raise SystemExit(f"error: unknown system {name!r} ({', '.join(SYSTEMS)})")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data-root", default="data/tiny")
    ap.add_argument("--preset", default="tiny", choices=["tiny", "heldout"],
                    help="training preset of every system (nets, PPO settings, env inputs); its tree is --data-root")
    ap.add_argument("--steps", type=int, default=20_480, help="env steps per system (default: a throughput run)")
    ap.add_argument("--test-episodes", type=int, default=50, help="test episodes per system (same for all)")
    ap.add_argument("--threads", type=int, default=2, help="torch threads of every system (the cores)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--systems", default=",".join(SYSTEMS), help="comma-separated, run in this order")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    cfg = build_config(args.preset, "avn", args.steps, [], args.seed, "cpu", None)
    data = SoundSpacesData(args.data_root, cfg.dataset)
    print(machine_line(), flush=True)
    print(f"{args.preset} preset, AVN, {cfg.num_envs} envs, T={cfg.ppo.num_steps}, {args.steps} env steps per system, "
          f"{args.threads} torch threads; test: {args.test_episodes} episodes of {cfg.eval_split}", flush=True)
    rows = []
    for name in args.systems.split(","):
        t = time.perf_counter()
        got = run_system(name, args, data, cfg)
        if got is None:
            continue
        prog, pol = got
        wall = time.perf_counter() - t
        agg = pol.get("test") or score_gym(data, cfg.eval_split, cfg.env, pol["act"], pol["reset"],
                                           args.test_episodes)
        rows.append((name, prog.median_sps(), prog.t_sr, wall, agg["success"]["mean"], agg["spl"]["mean"]))
        print(f"  {name}: {rows[-1][1]:.0f} env steps/s (median), train {wall:.0f} s, test SR {rows[-1][4]:.2f}",
              flush=True)
    print("\n| system | env steps/s (median) | time to training SR 0.9 | train wall | test SR | test SPL |")
    print("|---|---|---|---|---|---|")
    for name, sps, tsr, wall, sr, spl in rows:
        print(f"| {name} | {sps:.0f} | {'not reached' if tsr is None else f'{tsr:.0f} s'} | {wall:.0f} s | "
              f"{sr:.2f} | {spl:.3f} |")
    # saavn's distributed path when it ran (the system the issue asks about), else the local trainer
    ours = next((r for r in rows if r[0] == "saavn-up"), None) or next((r for r in rows if r[0].startswith("saavn")),
                                                                       None)
    peers = [r for r in rows if not r[0].startswith("saavn")]
    if ours and peers:
        fast = max(peers, key=lambda r: r[1])
        y = "n/a" if ours[2] is None or fast[2] is None else f"{ours[2] / fast[2]:.2f}"
        print(f"\nratio saavn / fastest peer: env steps/s {ours[1] / fast[1]:.2f}, time to SR 0.9 {y} "
              f"({ours[0]} / {fast[0]})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
