"""Sample Factory (APPO) on saavn's gymnasium env: the peer of bench/peers.py that needs its own interpreter.

Sample Factory 2.1.1 (the latest release) pins ``numpy<2`` and ``gymnasium<1.0`` while saavn runs on numpy 2 and
gymnasium 1.x, so the two cannot share one environment. bench/peers.py makes ``.venv-peers/sample-factory`` (numpy
1.26, gymnasium 0.29, the same torch, saavn's other dependencies) and runs this file there; it prints one JSON line
``{"sps": .., "t_sr": .., "wall": .., "test": {metric: {mean, se}}}``.

What is the same as saavn's tiny preset: the env (``SaavnGymEnv``, agent alone), its observation sizes, saavn's
``ObsEncoder`` (the visual and audio CNNs) as SF's encoder, a GRU core of the preset's hidden size, 8 envs (2 rollout
workers × 4), rollout T = 64, 4 epochs over 2 minibatches, learning rate, γ, λ, clip ratio, value and entropy
coefficients, gradient clipping. What differs (SF's own design): sampling is asynchronous (APPO: rollout workers,
a policy worker and the learner in separate processes, double-buffered sampling), the policy may lag the learner by
a version, SF's value clipping and its shared-weights actor-critic heads. Test scoring is bench/peers.py's
``score_gym`` on the same episodes, in this process, with the trained SF actor-critic.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import re
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

ENV_NAME = "saavn_audiogoal"
FPS_LINE = re.compile(r"Fps is \(10 sec: ([0-9.]+)")


# SF starts its processes with ``spawn``: the env factory and the encoder are pickled by reference, so they live at
# module level and read the run's settings from the environment every child inherits.
_DATA, _SPLIT, _EPISODES, _SEED = "SAAVN_SF_DATA_ROOT", "SAAVN_SF_SPLIT", "SAAVN_SF_EPISODES", "SAAVN_SF_SEED"
_PRESET = "SAAVN_SF_PRESET"


def _preset():
    from saavn_common.run_config import build_config

    return build_config(os.environ.get(_PRESET, "tiny"), "avn", 1, [], int(os.environ.get(_SEED, "0")), "cpu", None)


def _data():
    from saavn_common.data import SoundSpacesData

    return SoundSpacesData(os.environ[_DATA], _preset().dataset)


class Logged(gym.Wrapper):
    """Appends each finished episode's (time, success) to a per-env file: the parent tells from all of them when the
    training SR over the last episodes first reached the target (SF's own summaries hold no success rate)."""

    def __init__(self, env, path: str) -> None:
        super().__init__(env)
        self._fh = open(path, "a", buffering=1)

    def step(self, action):
        obs, r, term, trunc, info = self.env.step(int(action))
        if "episode_metrics" in info:
            self._fh.write(json.dumps({"t": time.time(), "success": info["episode_metrics"]["success"]}) + "\n")
        return obs, r, term, trunc, info


def make_env(full_env_name, cfg=None, env_config=None, render_mode=None):
    """SF's env factory: one SaavnGymEnv (agent alone, the tiny preset's env config) per worker and vector index."""
    from saavn_common.env.gym_env import SaavnGymEnv

    seed = int(os.environ.get(_SEED, "0"))
    idx = 0 if env_config is None else env_config.worker_index * 100 + env_config.vector_index
    env = SaavnGymEnv(_data(), os.environ[_SPLIT], _preset().env, seed=seed * 1000 + idx)
    return Logged(env, os.path.join(os.environ[_EPISODES], f"episodes-{os.getpid()}-{idx}.jsonl"))


def make_encoder(cfg, obs_space):
    """saavn's visual + audio CNNs (the same ``ObsEncoder`` as AgentNet's) as SF's encoder."""
    from sample_factory.model.encoder import Encoder  # SF exists only in its own interpreter: imported here

    from saavn_common.rl.networks import ObsEncoder

    class SaavnEncoder(Encoder):
        def __init__(self, cfg) -> None:
            super().__init__(cfg)
            spec = {k: (sp.shape, sp.dtype) for k, sp in obs_space.spaces.items()}
            self.enc = ObsEncoder(spec, _preset().model)

        def forward(self, obs_dict):
            return self.enc(obs_dict)

        def get_out_size(self) -> int:
            return self.enc.out_size
    return SaavnEncoder(cfg)


def _register(data_root: str, split: str, episodes_dir: str, seed: int) -> None:
    from sample_factory.algo.utils.context import global_model_factory
    from sample_factory.envs.env_utils import register_env

    os.environ.update({_DATA: data_root, _SPLIT: split, _EPISODES: episodes_dir, _SEED: str(seed)})
    register_env(ENV_NAME, make_env)
    global_model_factory().register_encoder_factory(make_encoder)


def sf_argv(steps: int, seed: int, train_dir: str, experiment: str) -> list[str]:
    """The tiny preset's PPO settings in SF's flags (bench/peers.py's docstring lists what cannot match)."""
    c = _preset()
    p = c.ppo
    batch = p.num_steps * c.num_envs
    return [f"--env={ENV_NAME}", "--algo=APPO", f"--experiment={experiment}", f"--train_dir={train_dir}",
            "--device=cpu", f"--seed={seed}", f"--train_for_env_steps={steps}",
            "--num_workers=2", f"--num_envs_per_worker={c.num_envs // 2}", "--worker_num_splits=2",
            f"--rollout={p.num_steps}", f"--recurrence={p.num_steps}", f"--batch_size={batch // p.num_minibatches}",
            f"--num_batches_per_epoch={p.num_minibatches}", f"--num_epochs={p.epochs}",
            f"--learning_rate={p.lr}", f"--adam_eps={p.adam_eps}", f"--gamma={p.gamma}", f"--gae_lambda={p.gae_lambda}",
            f"--ppo_clip_ratio={p.clip}", f"--value_loss_coeff={p.value_coef}",
            f"--exploration_loss_coeff={p.entropy_coef}", f"--max_grad_norm={p.max_grad_norm}",
            "--use_rnn=True", "--rnn_type=gru", f"--rnn_size={c.model.hidden_size}", "--rnn_num_layers=1",
            "--decoder_mlp_layers", "--normalize_input=False", "--normalize_returns=False",
            "--save_every_sec=100000", "--save_best_every_sec=100000", "--experiment_summaries_interval=10",
            "--with_wandb=False", "--decorrelate_envs_on_one_worker=False", "--keep_checkpoints=1"]


def first_time_at(episodes_dir: str, t0: float, window: int, target: float) -> float | None:
    """Seconds from ``t0`` until the SR of the last ``window`` finished episodes (all envs, by time) first ≥ target."""
    eps = []
    for f in glob.glob(os.path.join(episodes_dir, "episodes-*.jsonl")):
        eps += [json.loads(line) for line in Path(f).read_text().splitlines() if line.strip()]
    eps.sort(key=lambda e: e["t"])
    s = [float(e["success"]) for e in eps]
    for i in range(window, len(s) + 1):
        if sum(s[i - window:i]) / window >= target:
            return eps[i - 1]["t"] - t0
    return None


def load_policy(train_dir: str, experiment: str, argv: list[str]) -> dict:
    """The trained actor-critic (SF's last checkpoint) as ``act`` / ``reset`` for bench/peers.py's score_gym."""
    from sample_factory.algo.learning.learner import Learner
    from sample_factory.algo.utils.make_env import make_env_func_batched
    from sample_factory.cfg.arguments import load_from_checkpoint, parse_full_cfg, parse_sf_args
    from sample_factory.model.actor_critic import create_actor_critic
    from sample_factory.utils.attr_dict import AttrDict

    parser, _ = parse_sf_args(argv, evaluation=True)
    cfg = load_from_checkpoint(parse_full_cfg(parser, argv))
    env = make_env_func_batched(cfg, env_config=AttrDict(worker_index=0, vector_index=0, env_id=0))
    ac = create_actor_critic(cfg, env.observation_space, env.action_space)
    ac.eval()
    where = Learner.checkpoint_dir(cfg, 0)
    # SF's checkpoint holds numpy scalars (its best-reward record); torch >= 2.6 loads weights_only by default, so
    # allow exactly those types rather than unpickling arbitrary objects
    with torch.serialization.safe_globals([np.core.multiarray.scalar, np.dtype, type(np.dtype(np.float64)),
                                           type(np.dtype(np.float32)), type(np.dtype(np.int64))]):
        ckpt = Learner.load_checkpoint(Learner.get_checkpoints(where, "checkpoint_*"), torch.device("cpu"))
    if ckpt is None:
        raise RuntimeError(f"no loadable Sample Factory checkpoint under {where}")
    ac.load_state_dict(ckpt["model"])
    state: dict = {}

    def reset() -> None:
        state["h"] = torch.zeros(1, cfg.rnn_size)

    @torch.no_grad()
    def act(obs) -> int:
        o = ac.normalize_obs({k: torch.from_numpy(np.asarray(v)[None]) for k, v in obs.items()})
        out = ac(o, state["h"])
        state["h"] = out["new_rnn_states"]
        return int(out["actions"].reshape(-1)[0])
    return {"act": act, "reset": reset}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data-root", required=True)
    ap.add_argument("--steps", type=int, required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--test-episodes", type=int, default=50)
    ap.add_argument("--preset", default="tiny", choices=["tiny", "heldout"])
    ap.add_argument("--out", required=True, help="SF's train_dir (experiment files, checkpoints, logs)")
    ap.add_argument("--score-only", action="store_true", help="score the run already trained under --out")
    args = ap.parse_args()

    from sample_factory.cfg.arguments import parse_full_cfg, parse_sf_args
    from sample_factory.train import run_rl

    from peers import SR_TARGET, SR_WINDOW, score_gym
    from saavn_common.data import SoundSpacesData
    from saavn_common.run_config import build_config

    os.environ[_PRESET] = args.preset  # before SF spawns its workers: they build their envs from _preset()
    pcfg = build_config(args.preset, "avn", args.steps, [], args.seed, "cpu", None)
    episodes_dir = os.path.join(args.out, "episodes")
    os.makedirs(episodes_dir, exist_ok=True)
    _register(args.data_root, pcfg.train_split, episodes_dir, args.seed)
    argv = sf_argv(args.steps, args.seed, args.out, "peer")
    parser, _ = parse_sf_args(argv)
    cfg = parse_full_cfg(parser, argv)
    timing = Path(args.out, "timing.json")
    if not args.score_only:
        t0 = time.time()
        status = run_rl(cfg)
        if status != 0:
            print(json.dumps({"error": f"sample factory exited with status {status}"}))
            return 1
        timing.write_text(json.dumps({"t0": t0, "wall": time.time() - t0}))
    t0, wall = (json.loads(timing.read_text())[k] for k in ("t0", "wall"))
    log = Path(args.out, "peer", "sf_log.txt").read_text(errors="replace")
    fps = [float(x) for x in FPS_LINE.findall(log) if x != "nan" and float(x) > 0]
    pol = load_policy(args.out, "peer", argv)
    test = score_gym(SoundSpacesData(args.data_root, pcfg.dataset), pcfg.eval_split, pcfg.env, pol["act"],
                     pol["reset"], args.test_episodes)
    print(json.dumps({"sps": statistics.median(fps) if fps else float("nan"), "t_sr": first_time_at(
        episodes_dir, t0, SR_WINDOW, SR_TARGET), "wall": wall, "test": test}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
