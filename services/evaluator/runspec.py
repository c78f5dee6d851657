"""What the evaluator needs to know about the run: its configuration (from the learner's ``config`` queryable) and
the networks built for it."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import torch

from saavn_common.bus.wire import Weights
from saavn_common.errors import ConfigError
from saavn_common.run_config import ClusterConfig
from saavn_common.rl.variants import Variant, parse_variant

log = logging.getLogger(__name__)


@dataclass
class RunSpec:
    cfg: ClusterConfig
    variant: Variant

    @classmethod
    def from_config(cls, cfg: ClusterConfig) -> "RunSpec":
        return cls(cfg, parse_variant(cfg.variant))

    def default_split(self, available: list[str]) -> str:
        """The validation split matching the training split (train_telephone -> val_telephone)."""
        train = self.cfg.train_split
        cand = "val_" + train.split("_", 1)[1] if train.startswith("train_") else ""
        for split in (cand, "val_telephone", self.cfg.eval_split):
            if split and split in available:
                return split
        raise ConfigError(f"no validation split for {train!r} in the data (has: {', '.join(available)}); "
                          "name one with --split")


def needs_attacker(spec: RunSpec) -> bool:
    return bool(spec.variant.learned_heads)


# --- the run directory, for an evaluator that outlives the learner ---------------------------------------------------
# A final evaluation is asked for after the learner reached --steps and exited; an evaluator (re)started after that
# finds no `config` / `weights/latest` queryable. Under `saavn up` it shares the learner's run directory, which
# holds the same configuration (config.json) and the learner's last weights (checkpoint.pt, written at the end).

def config_from_run_dir(out: Path) -> ClusterConfig | None:
    """``RUN_DIR/config.json`` as the run's ClusterConfig, or None when there is none."""
    from saavn_common.run_config import config_from_json

    path = Path(out) / "config.json"
    try:
        return config_from_json(path.read_text())
    except FileNotFoundError:
        return None


def weights_from_run_dir(out: Path, run_id: str) -> Weights | None:
    """The learner's last checkpoint (``RUN_DIR/checkpoint.pt``) as a Weights message, or None without one."""
    from saavn_common.rl.checkpoint import read_checkpoint

    path = Path(out) / "checkpoint.pt"
    if not path.is_file():
        return None
    st = read_checkpoint(path, torch.device("cpu"))
    tensors = {net: {k: v.detach().float().numpy() if v.dtype == torch.bfloat16 else v.detach().numpy()
                     for k, v in st[net].items()}
               for net in ("agent", "attacker") if st.get(net) is not None}
    return Weights(run_id=run_id, version=int(st["version"]), epoch=int(st.get("epoch", 0)), tensors=tensors,
                   steps=int(st["step"]), update=int(st["update"]))


def run_config(bus, opts, stop) -> ClusterConfig | None:
    """The run's configuration from the learner's queryable; from the run directory when it holds one and the
    learner does not answer within ``--learner-wait-s`` (an evaluator restarted after the learner finished must
    still serve the final evaluation, not wait forever). None when stopped while waiting."""
    from saavn_common.errors import UserError
    from saavn_common.service import fetch_run_config

    if opts.once or not (Path(opts.out) / "config.json").is_file():
        return fetch_run_config(bus, stop, timeout_s=opts.wait_s if opts.once else None)
    try:
        return fetch_run_config(bus, stop, timeout_s=opts.learner_wait_s)
    except UserError:
        log.warning("the learner does not serve the run configuration: using %s/config.json", opts.out)
        return config_from_run_dir(Path(opts.out))
