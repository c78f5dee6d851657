"""What one PPO update reports (``PPOLearner.update``), typed: the curve, TensorBoard, Prometheus and the logs read
fields instead of parsing ``"<branch>/<term>"`` strings back out of a dict.

``flat()`` is the one place the stored names are made (``curve.jsonl`` rows, TensorBoard tags, recordings):
``agent/policy_loss``, ``pos/entropy``, ..., ``agent/audio_live``, ``loss``, ``lr``, ``grad_norm``, ``update_side``.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Mapping

BRANCHES = ("agent", "pos", "vol", "cat")   # the agent ω and the attacker's three heads ν^{pos,vol,cat}
SIDES = ("joint", "agent", "attacker")     # what the optimiser stepped (IDL alternates agent / attacker)


@dataclass(frozen=True)
class BranchStats:
    """One branch's terms of the loss (eq. (loss)), averaged over the update's minibatches."""

    policy_loss: float
    """−Â^j·log π^j (PPO-clip surrogate)."""
    value_loss: float
    """(V̂^j − V^j)², clipped if ``ppo.clip_value_loss``."""
    entropy: float
    """H[π^j] in nats."""
    approx_kl: float
    """E[(r − 1) − log r], r the probability ratio."""
    clipfrac: float
    """fraction of steps with |r − 1| > clip."""
    loss: float
    """L^j, the branch's total (policy + value + entropy terms, SA-PPO regulariser for the agent)."""


TERMS = tuple(f.name for f in fields(BranchStats))


@dataclass(frozen=True)
class UpdateStats:
    branches: dict[str, BranchStats]
    """the branches this update trained (fix/random attacker heads have none)."""
    loss: float
    """L = Σ_j w_j L^j, the joint loss that was minimised."""
    lr: float
    grad_norm: float
    """gradient norm before clipping (mean over minibatches)."""
    side: str = "joint"
    """one of :data:`SIDES`."""
    sa_kl: float | None = None
    """SA-MDP: KL(π(·|s) ‖ π(·|s+δ)) of the agent."""
    attacker_loss: float | None = None
    """L^ν = (L^cat + L^vol + L^pos) / 3 (reported, not minimised as such)."""
    attacker_total_value: float | None = None
    """mean of the attacker's total critic V^ν."""
    audio_live: float | None = None
    """fraction of the agent's audio-embedding units active on some step of the batch (networks.audio_live);
    0.0: the agent went deaf and will not recover."""

    @classmethod
    def from_means(cls, means: Mapping[str, float], lr: float, side: str,
                   audio_live: float | None = None) -> "UpdateStats":
        """From the minibatch means of ``joint_loss``'s stats (its ``"<branch>/<term>"`` keys)."""
        branches = {b: BranchStats(**{t: means[f"{b}/{t}"] for t in TERMS}) for b in BRANCHES if f"{b}/loss" in means}
        return cls(branches=branches, loss=means["loss"], lr=lr, grad_norm=means.get("grad_norm", float("nan")),
                   side=side, sa_kl=means.get("agent/sa_kl"), attacker_loss=means.get("attacker/loss"),
                   attacker_total_value=means.get("attacker/total_value"), audio_live=audio_live)

    def flat(self) -> dict[str, float]:
        """The stored names (curve rows, TensorBoard, recordings)."""
        out = {f"{b}/{t}": getattr(s, t) for b, s in self.branches.items() for t in TERMS}
        for key, v in (("agent/sa_kl", self.sa_kl), ("attacker/loss", self.attacker_loss),
                       ("attacker/total_value", self.attacker_total_value), ("agent/audio_live", self.audio_live)):
            if v is not None:
                out[key] = v
        out.update(loss=self.loss, lr=self.lr, grad_norm=self.grad_norm, update_side=float(SIDES.index(self.side)))
        return out
