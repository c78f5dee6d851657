"""The learner's flags, declared once: its ``--help``, its parsed options and the command line that starts it
(``saavn up``, deploy/) all come from :class:`LearnerOptions` (see ``saavn_common/options.py``)."""

from __future__ import annotations

import dataclasses
import json
import logging
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

from saavn_common import config as cfgmod
from saavn_common.options import to_argv
from saavn_common.run_config import ClusterConfig, build_cluster_config, saved_config
from saavn_common.service import ServiceOptions

MODULE = "services.learner"
log = logging.getLogger("saavn.learner")


@dataclass(kw_only=True)
class LearnerOptions(ServiceOptions):
    """The run's one learner: it resolves the run's configuration and serves it (and the weights) on the bus."""

    out: Path
    """run directory (config.json, checkpoint.pt, curve.jsonl, learning_curve.png, recordings/)."""
    preset: str = "tiny"
    """training preset (networks, PPO): tiny (small nets, fast) or paper (appendix G sizes); the data tree is
    --data-root (saavn up also names its generated data after this preset)."""
    variant: str = "saavn:PVC"
    """random, avn, saavn:P|V|C|PVC[,V=..,C=..], idl, sa-mdp."""
    steps: int | None = None
    """environment steps to train (default 100000; a resumed run keeps its own unless given)."""
    num_envs: int | None = None
    """environments per update (the run's num_envs, split over the workers)."""
    seed: int = 0
    """the run's seed."""
    device: str = "auto"
    """torch device for the update: auto (CUDA when present), cpu, cuda."""
    resume: bool = False
    """continue the run in --out from its checkpoint (a fresh start when there is none yet)."""
    config: str | None = None
    """YAML/TOML/JSON config file (ClusterConfig keys)."""
    set: list[str] = field(default_factory=list)
    """config override KEY=VALUE, e.g. --set dist.chunks_per_update=4 --set ppo.lr=5e-4."""
    expect_workers: int = 0
    """sim workers the deployment starts (saavn up --workers, compose SAAVN_WORKERS): exported as
    saavn_learner_workers_expected for the alert on fewer live workers; 0 = not said, no alert."""
    _ranges: ClassVar[dict[str, tuple]] = {**ServiceOptions._ranges, "steps": (1, None), "num_envs": (1, 1024),
                                           "expect_workers": (0, 100000)}

    def resolve_config(self) -> ClusterConfig:
        """preset ← --config file ← --set overrides; a resumed run starts from its own config.json."""
        saved = self.out / "config.json"
        if self.resume and saved.is_file():
            cfg = cfgmod.from_dict(ClusterConfig, cfgmod.apply_overrides(saved_config(json.loads(saved.read_text())),
                                                                         self.set))
            if self.steps is not None:
                cfg = dataclasses.replace(cfg, steps=self.steps)
            if self.variant != cfg.variant:
                log.warning("--variant %s ignored: the resumed run trains %s", self.variant, cfg.variant)
            return cfg
        return build_cluster_config(self.preset, self.variant, self.steps or 100_000, self.set, self.seed,
                                    self.device, self.num_envs, config_file=self.config)

    def command(self, *bus_flags: str) -> list[str]:
        """The process command line that starts this learner."""
        return [sys.executable, "-m", MODULE, *bus_flags, *to_argv(self)]
