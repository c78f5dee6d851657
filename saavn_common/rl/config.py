"""Learning configuration: network sizes (:class:`ModelConfig`) and the joint PPO update (:class:`PPOConfig`).

Defaults follow the paper's appendix G table (Algorithm parameters) and SoundSpaces' av_nav model.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import ClassVar, Literal

from ..errors import ConfigError


@dataclass
class ModelConfig:
    """Sizes and options of the agent and attacker networks (SoundSpaces av_nav shape by default)."""

    hidden_size: int = 512
    """GRU hidden units (paper appendix G 'hidden size' 512); one layer."""
    visual_size: int = 512
    """output width of the visual CNN's final Linear+ReLU (paper: 512)."""
    audio_size: int = 512
    """output width of the audio CNN's final Linear+ReLU (paper: 512)."""
    conv_channels: tuple[int, int, int] = (32, 64, 64)
    """channels of the three conv layers of both CNNs (av_nav: 32, 64, 64)."""
    audio_scale: float = 1.0
    """constant the spectrogram is multiplied by before the audio CNN. 1.0 = SoundSpaces (log1p values fed
    directly). At the PCM amplitude (env.audio) the log1p spectrogram has mean ~5, std ~2.5 on the tiny tree (unit
    amplitude: 0.07 / 0.25); 0.1 ≈ 1/ln(32767) puts int16 full scale at ~1 — the same function class (a rescaled
    first conv), a smaller initial activation scale: the tiny preset's value (docs/evaluation.md)."""
    audio_shift: float = 0.0
    """constant subtracted from the spectrogram before ``audio_scale``: the audio CNN sees (x - shift) * scale.
    0.0 = SoundSpaces. The log1p spectrogram is all positive with a mean of twice its std, so at kaiming init the
    first conv's output is mostly that mean times each filter's weight sum: with tiny's 8 channels, some seeds leave
    the audio features almost constant (per-unit std 0.004 against 0.05 for others) and the first updates silence
    every audio unit for good (a deaf agent). Unpadded convolutions absorb the shift into the first bias: the same
    function class, a centred input (docs/results.md 'Why seed 1 did not learn')."""
    visual: Literal["depth", "rgb", "rgbd", "none"] = "depth"
    """which camera inputs feed the visual CNN; RGB is divided by 255 and concatenated with depth on channels."""
    fusion: Literal["concat", "multiply"] = "concat"
    """how the visual and audio embeddings are fused before the GRU: concatenation (paper default) or the
    element-wise product of appendix 'multi-modal fusion ablation' (needs visual_size == audio_size)."""
    attacker_prev_action: bool = True
    """condition the attacker's GRU input on an embedding of its previous (pos, vol, cat) action."""
    prev_action_embed: int = 16
    """width of each previous-action embedding (one per attacker head) when attacker_prev_action is on."""
    attacker_sharing: Literal["separate", "shared"] = "separate"
    """with several attackers: one network each ('separate') or one network with an attacker-id one-hot input."""

    _ranges: ClassVar[dict[str, tuple]] = {
        "hidden_size": (1, 8192), "visual_size": (1, 8192), "audio_scale": (0.0, None), "audio_size": (1, 8192), "prev_action_embed": (1, 512),
    }

    def validate(self) -> None:
        if self.fusion == "multiply" and self.visual != "none" and self.visual_size != self.audio_size:
            raise ConfigError("config key 'model.fusion': 'multiply' needs model.visual_size == model.audio_size "
                              f"(got {self.visual_size} and {self.audio_size})")
        if any(c < 1 for c in self.conv_channels):
            raise ConfigError("config key 'model.conv_channels': every channel count must be >= 1")

    @classmethod
    def preset(cls, name: str) -> "ModelConfig":
        """'default' (paper sizes, ~4.3 M agent parameters) or 'small' (fast nets for tests and tiny runs)."""
        if name == "default":
            return cls()
        if name == "small":
            return cls(hidden_size=64, visual_size=64, audio_size=64, conv_channels=(8, 16, 16), prev_action_embed=8)
        raise ConfigError(f"unknown model preset '{name}' (known: default, small)")


@dataclass
class PPOConfig:
    """The joint PPO objective of the paper's Eq. (loss) and the optimiser around it (appendix G defaults)."""

    lr: float = 2.5e-4
    """Adam learning rate (appendix G / appendix D: 2.5e-4)."""
    adam_eps: float = 1e-5
    """Adam epsilon (habitat/SoundSpaces PPO uses 1e-5)."""
    clip: float = 0.1
    """PPO ratio clip ε, also used to clip the value update (appendix G 'clip param' 0.1)."""
    epochs: int = 4
    """PPO epochs over each rollout (appendix G 'ppo epoch' 4)."""
    num_minibatches: int = 1
    """minibatches per epoch (appendix G 'num mini batch' 1); recurrent minibatches split the env axis."""
    value_coef: float = 0.5
    """value_loss_coef c_v multiplying the value loss (appendix G 'value loss coef' 0.5; SoundSpaces 0.5)."""
    value_half: float = 0.5
    """factor inside the value loss, c_v·value_half·(V−R)²: 0.5 = SoundSpaces/habitat ppo.py
    ('value_loss = 0.5 * max(...).mean()'), so the squared error's weight is 0.25 as in SoundSpaces; 1.0 = the
    paper's Eq. (loss) read literally (weight 0.5, saavn before; a saved config without this key loads as 1.0)."""
    entropy_coef: float = 0.02
    """entropy bonus β. DEFAULT 0.02 = appendix G 'entropy coef'; the text of appendix D (and the table's separate
    'β' row) say 0.01 — set 0.01 to follow that reading; SoundSpaces' av_nav configs
    (train_telephone/audiogoal_depth.yaml) use 0.20 (its default.py 0.01)."""
    max_grad_norm: float = 0.5
    """global gradient-norm clip over all trained parameters (appendix G 0.5)."""
    clip_value_loss: bool = True
    """use PPO's clipped value loss max((V-R)², (V_old+clip(V-V_old)-R)²) (SoundSpaces default)."""
    normalize_advantage: bool = True
    """standardise each branch's advantages over the (mini)batch (SoundSpaces/habitat default)."""
    gamma: float = 0.99
    """discount γ (appendix G)."""
    gae_lambda: float = 0.95
    """GAE τ/λ (appendix G)."""
    num_steps: int = 150
    """rollout length T per update (appendix G 'num steps' 150)."""
    w_cat: float = 1 / 6
    """w1: weight of the attacker category branch L^{ν,cat} in the total loss."""
    w_vol: float = 1 / 6
    """w2: weight of the attacker volume branch L^{ν,vol}."""
    w_pos: float = 1 / 6
    """w3: weight of the attacker position branch L^{ν,pos}."""
    w_agent: float = 1 / 2
    """w4: weight of the agent branch L^ω."""
    normalize_branch_weights: bool = True
    """divide the weights by the sum over the branches that are actually learned, so SAAVN:PVC is exactly
    Eq. (loss) (weights sum to 1) while AVN (agent branch only) reduces to plain PPO instead of 0.5·L^ω."""
    attacker_advantage: Literal["per_head", "total"] = "per_head"
    """'per_head': Â^j from each head's own critic V^j (Eq. loss); 'total': all attacker heads use the attacker's
    total critic V^ν = Σ w_k V^k / Σ w_k (weighted sum of its learned critics)."""
    lr_anneal: bool = False
    """linearly decay the learning rate to 0 over the run (appendix G: False; CleanRL CartPole: True)."""
    threads: int = 1
    """torch CPU threads (torch.set_num_threads). 1 by default: on a shared 2-core machine 2 threads made the
    tiny-preset loop 5× slower (OpenMP oversubscription); raise it on an idle many-core host."""
    sa_epsilon: float = 0.5
    """SA-MDP: L∞ radius ε of the spectrogram perturbation δ (in spectrogram units, i.e. log-magnitude)."""
    sa_steps: int = 5
    """SA-MDP: projected-gradient-ascent steps on KL(π(·|s) ‖ π(·|s+δ))."""
    sa_step_size: float = 0.2
    """SA-MDP: PGD step as a fraction of ε (sign-gradient steps of size sa_step_size·ε)."""
    sa_reg_coef: float = 0.0
    """SA-MDP: weight κ of the SA-PPO robustness regulariser κ·KL(π(·|s) ‖ π(·|s+δ)) added to L^ω (0 = off; the
    adversarial states are still applied to the rollouts)."""
    idl_period: int = 1
    """IDL: number of consecutive updates given to one side before switching (agent, then attacker, ...)."""

    _ranges: ClassVar[dict[str, tuple]] = {
        "lr": (0.0, 1.0), "clip": (0.0, 1.0), "epochs": (1, 1000), "num_minibatches": (1, 100000),
        "value_coef": (0.0, None), "value_half": (0.0, None), "entropy_coef": (0.0, None), "max_grad_norm": (0.0, None),
        "gamma": (0.0, 1.0), "gae_lambda": (0.0, 1.0), "num_steps": (1, 100000), "threads": (1, 256),
        "w_cat": (0.0, None), "w_vol": (0.0, None), "w_pos": (0.0, None), "w_agent": (0.0, None),
        "sa_epsilon": (0.0, None), "sa_steps": (0, 1000), "sa_step_size": (0.0, None), "sa_reg_coef": (0.0, None),
        "idl_period": (1, 1000000),
    }

    def branch_weights(self) -> dict[str, float]:
        return {"agent": self.w_agent, "pos": self.w_pos, "vol": self.w_vol, "cat": self.w_cat}


def cartpole_ppo() -> PPOConfig:
    """CleanRL ppo.py's CartPole-v1 hyper-parameters expressed in PPOConfig (same update code)."""
    # CleanRL: 0.5 inside v_loss × vf_coef 0.5.
    return replace(PPOConfig(), lr=2.5e-4, clip=0.2, epochs=4, num_minibatches=4, entropy_coef=0.01,
                   value_coef=0.5, value_half=0.5, num_steps=128, lr_anneal=True, threads=1)

