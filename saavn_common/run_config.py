"""The run's one configuration: what to train and how (``TrainConfig``), the distributed learner's batching and
lag policy (``DistConfig``, inside ``ClusterConfig``), the training presets, and their composition

    preset  ←  variant / steps / seed / device / num_envs  ←  --config FILE (YAML/TOML/JSON)  ←  --set key=value

Both trainers (``saavn train --local``, the learner service) build it here; the learner serves it on the bus and
sim workers and evaluators decode it with :func:`config_from_json`. A *training preset* (``tiny``, ``paper``) sets
network sizes and PPO settings; a *data preset* (``saavn data make --preset``) says which tree to generate —
``saavn up --preset tiny`` means both (see README).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar, Literal

from .config import from_dict
from .env.config import EnvConfig
from .errors import ConfigError
from .rl.config import ModelConfig, PPOConfig
from .rl.variants import parse_variant


@dataclass
class TrainConfig:
    """One local training run."""

    variant: str = "avn"
    """training variant (random, avn, saavn:P|V|C|PVC[,V=0.1,C=person6], idl[:X], sa-mdp)."""
    steps: int = 100_000
    """environment steps (summed over the vector env) to train for."""
    num_envs: int = 4
    """parallel environments in the vector env (B)."""
    num_attackers: int = 1
    """attackers in the training env for the saavn/idl variants."""
    seed: int = 0
    """seed of torch, numpy, python and the environments."""
    dataset: str = "mp3d"
    """dataset folder of the data root (the tiny preset generates mp3d)."""
    missing_rirs: Literal["silence", "error"] = "silence"
    """an RIR file that is missing, empty or unreadable: silence with a counted warning (SoundSpaces' behaviour;
    ``saavn_data_rirs_missing_total``), or error: the service stops with one line naming the file (a real
    SoundSpaces tree copied incompletely must not train on silence)."""
    train_split: str = "train_telephone"
    """episodes used for training."""
    eval_split: str = "test_telephone"
    """episodes used for the final evaluation."""
    eval_episodes: int = 100
    """episodes per final evaluation setting (a smaller split is cycled: repeated passes of the stochastic policy)."""
    eval_deterministic: bool = False
    """evaluate with argmax actions instead of sampling (SoundSpaces evaluates by sampling)."""
    ckpt_every: int = 20
    """updates between checkpoints of ``saavn train --local`` (and environment re-seeds, see the module
    docstring); a distributed run checkpoints by dist.ckpt_every (setting this one for it is an error)."""
    log_every: int = 1
    """updates between progress lines."""
    window: int = 50
    """episodes in the running means of the progress display (appendix G 'reward window size' 50)."""
    device: str = "auto"
    """torch device: auto (CUDA when present), cpu, cuda, cuda:N."""
    model: ModelConfig = field(default_factory=ModelConfig)
    """network sizes (see ModelConfig)."""
    ppo: PPOConfig = field(default_factory=PPOConfig)
    """the joint PPO update (see PPOConfig)."""
    env: EnvConfig = field(default_factory=EnvConfig)
    """environment rewards/sensors (the variant sets the attacker part)."""

    _ranges: ClassVar[dict[str, tuple]] = {"steps": (1, None), "num_envs": (1, 1024), "num_attackers": (1, 16),
                                           "eval_episodes": (0, None), "ckpt_every": (1, None), "log_every": (1, None),
                                           "window": (1, None)}

    def validate(self) -> None:
        parse_variant(self.variant)


PRESETS: dict[str, dict] = {
    # tiny: small nets and short rollouts so a run fits in minutes on 2 CPU cores. lr 2e-3: at 1e-3 AVN reached
    # SR 1.0 but SPL only 0.67 on the test split after 300 k steps (seed 0); 2e-3 sharpens the paths in budget
    # (docs/results.md, bench/learning.py).
    # Inputs and value loss: the earlier saavn settings (unit clip amplitude, resample_poly, zero-padded STFT, value
    # loss weight 1.0), not SoundSpaces' (the defaults, the paper preset). At SoundSpaces' values (with the PCM-scale
    # spectrogram scaled by 0.1 before the audio CNN) 3 of 5 AVN / SAAVN:PVC runs had learned at 150 k steps, against
    # 6 of 6 with these by 150 k (docs/results.md 'Tiny preset at SoundSpaces-exact inputs'): in the log domain
    # the goal's few-dB loudness lead over its neighbours becomes a small offset on a large one. Attacker heads and
    # category pool follow the defaults (heard pool; volume by skipping, the 3-way head applies only when sliding).
    # SA-MDP ε 0.05: the default 0.5 is sized for the PCM-scale spectrogram (std 3.18 log1p units over random
    # walks on data/tiny); at unit amplitude the std is 0.29, so 0.5 was 1.7 σ on every bin and SA-MDP never
    # learned (clean SPL 0.04 at 300 k). 0.05 keeps the default's ratio ε/σ ≈ 0.16.
    "tiny": {"model": dataclasses.asdict(ModelConfig.preset("small")), "num_envs": 8,
             "ppo": {"num_steps": 64, "lr": 2e-3, "num_minibatches": 2, "value_half": 1.0, "sa_epsilon": 0.05},
             "env": {"audio": {"amplitude": "unit", "resample": "poly", "stft_pad": "constant"}}},
    # heldout: the held-out-scene benchmark (data preset `heldout`: 14 training, 4 validation, 6 test houses).
    # Tiny's nets and PPO batch, but SoundSpaces' own inputs and value loss (the defaults, as the paper preset), so
    # its numbers are about the paper's setting, not tiny's earlier input settings. One network setting differs
    # from the paper preset: the audio CNN sees the PCM-scale log1p spectrogram standardised, (x - 4.6) * 0.4
    # (model.audio_shift / audio_scale; mean 4.55, std 2.43 over random walks in the training houses, printed by
    # bench/audio_units.py --init-seeds). Unpadded convolutions absorb it into the first layer: the same function
    # class. Fed as it is (SoundSpaces), AVN seed 0 learned nothing by 138 k steps; scaled by 0.1 (this preset
    # until 2026-12-18) seeds 0 learned and seed 1 went deaf (every audio unit dead from the first updates, for
    # AVN and SAAVN:PVC alike): an all-positive input of mean 2x its std leaves some seeds' audio features nearly
    # constant at init. Standardised, seeds 0-2 all keep hearing (docs/results.md 'Why seed 1 did not learn').
    "heldout": {"model": {**dataclasses.asdict(ModelConfig.preset("small")), "audio_shift": 4.6, "audio_scale": 0.4},
                "num_envs": 8, "ppo": {"num_steps": 64, "lr": 2e-3, "num_minibatches": 2}},
    "paper": {},
}


def build_config(preset: str, variant: str, steps: int, overrides: list[str], seed: int, device: str,
                 num_envs: int | None, *, cls: type = TrainConfig, config_file: str | Path | None = None):
    """Preset ← variant/steps/seed/device/num_envs ← ``config_file`` (YAML/TOML/JSON) ← ``--set`` overrides."""
    if preset not in PRESETS:
        raise ConfigError(f"unknown preset '{preset}' (known: {', '.join(PRESETS)})")
    from . import config as cfgmod

    base = json.loads(json.dumps(PRESETS[preset]))
    base.update(variant=variant, steps=steps, seed=seed, device=device)
    if num_envs is not None:
        base["num_envs"] = num_envs
    return cfgmod.load(cls, config_file, overrides, base=base)


@dataclass
class DistConfig:
    """How the distributed learner turns trajectory chunks into PPO updates."""

    chunks_per_update: int = 2
    """trajectory chunks (one worker's T steps of its K envs each) per PPO update: the paper's synchronous
    semantics with the chunks of all workers in one batch (saavn up sets it to --workers)."""
    max_policy_lag: int = 1
    """largest accepted (learner version − chunk policy version); older chunks are handled by stale_chunks."""
    stale_chunks: Literal["drop", "correct", "vtrace"] = "drop"
    """chunks over max_policy_lag: drop them; ``correct``: keep them with their values and bootstraps re-estimated
    by the current critics (the PPO ratio against the logged behaviour log-probs is the policy's importance
    weight); ``vtrace``: also today's log-probs as PPO's old policy and V-trace's truncated weights min(1, π/μ)
    in the advantages (rl/offpolicy.py). With max_policy_lag 0, every chunk of an older version is corrected."""
    worker_chunks_per_version: int = 1
    """most chunks a worker samples with one policy version before it waits for newer weights (0 = never wait).
    1 (default): synchronous, on-policy PPO as the paper's (with chunks_per_update = workers every update is lag
    0; extra workers' chunks are used at lag 1). 2 overlaps sampling with the update (nearly every update at lag 1,
    more steps/s), but on the tiny preset 2 of 4 runs at lag 1 never learned to stop (AVN s1, SAAVN:PVC s0) while
    the synchronous rerun of AVN s1 did: docs/results.md."""
    envs_per_worker: int = 0
    """environments K of a worker started without --num-envs. 0 = num_envs // chunks_per_update, so that one
    update consumes num_envs × T steps from chunks_per_update workers: the local trainer's batch (8 envs locally
    = 2 workers × 4 under `saavn up`)."""
    queue_chunks: int = 64
    """bound of the queue between the bus callback and the update thread; a full queue drops (and counts) chunks."""
    ckpt_every: int = 20
    """updates between atomic checkpoints (one is also written on SIGTERM/stop and at the end)."""
    ckpt_every_s: float = 30.0
    """also checkpoint after an update once this many seconds have passed since the last checkpoint (or the
    start), whatever ckpt_every says: a kill -9 of the learner loses at most this much training plus the update in
    flight, also before its first ckpt_every-th update (docs/faults.md). 0 = by update count only."""
    max_seq_gap: int = 1000
    """largest step forward in a worker life's chunk sequence numbers the learner accepts (a worker numbers its
    chunks 0, 1, 2 ... per life; a few may be lost in transit). A bigger jump is refused and counted, never
    adopted: one forged chunk with seq 2**62 must not make every later chunk of that life a 'duplicate'."""
    keep_every: int = 500
    """besides the latest checkpoint.pt, keep the one of every keep_every-th update as checkpoints/v<version>.pt
    (0 = none): a week-long run can go back to an earlier policy."""
    keep_max: int = 10
    """most kept checkpoints under checkpoints/ (the oldest is removed first)."""
    weights_dtype: Literal["float32", "float16"] = "float32"
    """dtype of the float32 parameters in the weights broadcast. float16 halves the bytes (31.8 -> 15.9 MB for the
    paper-size nets; bench/bus.py) at ~3 significant digits; entries beyond float16's range stay float32. Workers
    sample with the widened weights they loaded and log those behaviour log-probs, so PPO's ratio stays exact;
    the learner keeps training its float32 weights. float32 (default): the workers load the learner's weights
    bit for bit."""
    heartbeat_s: float = 1.0
    """seconds between heartbeats of every service."""
    worker_timeout_s: float = 10.0
    """a worker without a heartbeat for this long no longer counts as alive."""

    _ranges: ClassVar[dict[str, tuple]] = {"chunks_per_update": (1, 4096), "max_policy_lag": (0, 1_000_000),
                                           "worker_chunks_per_version": (0, 1_000_000), "envs_per_worker": (0, 1024),
                                           "queue_chunks": (1, 100_000), "ckpt_every": (1, None),
                                           "ckpt_every_s": (0.0, None), "max_seq_gap": (1, None),
                                           "keep_every": (0, None), "keep_max": (1, 100_000),
                                           "heartbeat_s": (0.05, 60.0), "worker_timeout_s": (0.1, 3600.0)}


@dataclass
class ClusterConfig(TrainConfig):
    """A distributed run: TrainConfig (variant, nets, PPO, env; ``num_envs`` is the default K per worker) + dist."""

    dist: DistConfig = field(default_factory=DistConfig)
    """the distributed learner's batching and stale-chunk policy (see DistConfig)."""
    init_agent: str = ""
    """a checkpoint (an AVN run's ``checkpoints/best.pt``, a shipped one) whose agent starts a new run: the attacker
    joins a trained agent, and the run counts its steps and versions on from that checkpoint's, so ``steps`` stays
    the total budget. "" (default): the agent starts at initialisation, as in the paper."""

    def worker_envs(self) -> int:
        """K of a worker that was not given --num-envs (see DistConfig.envs_per_worker)."""
        return self.dist.envs_per_worker or max(1, self.num_envs // self.dist.chunks_per_update)


LOCAL_ONLY = {"ckpt_every": "dist.ckpt_every"}
"""TrainConfig keys that only ``saavn train --local`` reads -> the key a distributed run has instead (one owner
each: set for ``saavn up``, the local one would do nothing)."""


def build_cluster_config(preset: str, variant: str, steps: int, overrides: list[str] | None = None, seed: int = 0,
                         device: str = "auto", num_envs: int | None = None,
                         config_file: str | Path | None = None) -> ClusterConfig:
    cfg = build_config(preset, variant, steps, list(overrides or []), seed, device, num_envs, cls=ClusterConfig,
                       config_file=config_file)
    for key, instead in LOCAL_ONLY.items():
        if getattr(cfg, key) != getattr(TrainConfig, key):
            raise ConfigError(f"{key} is `saavn train --local`'s; a distributed run (saavn up, the learner) "
                              f"reads {instead}: set that instead")
    return cfg


LEGACY_KEYS: dict = {
    "env": {"audio": {"amplitude": "unit", "resample": "poly", "stft_pad": "constant"},
            "attacker": {"cat_pool": "all", "slide_head": "level", "cat_head": "all"}},
    "ppo": {"value_half": 1.0},
}
"""Keys added with the SoundSpaces-exact defaults (docs/evaluation.md), at the values saavn used before them: a
run config saved without a key (config.json, a checkpoint's 'config') loads it at the old value, so an earlier
run evaluates and resumes exactly as it was trained. New runs record every key."""


def saved_config(raw: dict) -> dict:
    """A saved run config dict with the keys it predates filled in at their earlier values (LEGACY_KEYS); only
    where the saved dict has the enclosing table (a saved config is complete, a partial user file is not saved)."""
    def fill(d: dict, legacy: dict) -> dict:
        out = dict(d)
        for k, v in legacy.items():
            if isinstance(v, dict):
                if isinstance(out.get(k), dict):
                    out[k] = fill(out[k], v)
                elif k not in out and isinstance(d, dict) and d:
                    out[k] = json.loads(json.dumps(v))
            elif k not in out:
                out[k] = v
        return out

    if not isinstance(raw, dict):
        return raw
    return fill(raw, {k: v for k, v in LEGACY_KEYS.items() if isinstance(raw.get(k), dict)})


def load_saved(raw: dict, cls: type | None = None):
    """TrainConfig or ClusterConfig (``'dist'`` in the dict) of a saved run config, old keys filled (saved_config)."""
    raw = saved_config(raw)
    return from_dict(cls or (ClusterConfig if "dist" in raw else TrainConfig), raw)


def config_from_json(text: str) -> ClusterConfig:
    """The config a learner served (JSON of ``to_dict(ClusterConfig)``); ConfigError when it does not fit."""
    try:
        data = json.loads(text)
    except ValueError as exc:
        raise ConfigError(f"run config is not JSON: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError("run config must be a JSON object")
    return from_dict(ClusterConfig, saved_config(data))
