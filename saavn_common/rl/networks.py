"""Agent and attacker networks (SoundSpaces av_nav shape) and the MLP policy used on gymnasium benchmarks.

Every policy works on time-major sequences: observations ``(T, B, ...)``, masks ``(T, B)`` (0.0 where ``obs[t]``
starts a new episode, so the GRU state is zeroed before step t) and an initial hidden state ``(B, H)``.
Parameters travel on the bus as named numpy arrays (``module_arrays`` / ``load_arrays``, the ``wire.Weights``
contents).
"""

from __future__ import annotations

import math
import warnings
from typing import Mapping, Sequence

import numpy as np
import torch
from torch import Tensor, nn

from ..bus.codec import DTYPES, WireError
from ..env.config import HEADS  # attacker action components, in the env's attacker_action order
from ..errors import ConfigError
from .config import ModelConfig


ObsSpec = Mapping[str, tuple[Sequence[int], object]]


def conv_out(size: Sequence[int], kernels: Sequence[tuple[int, int]], strides: Sequence[tuple[int, int]]) -> tuple[int, int]:
    """Spatial size after unpadded convolutions (floor((d - k) / s) + 1 per layer)."""
    h, w = int(size[0]), int(size[1])
    for (kh, kw), (sh, sw) in zip(kernels, strides):
        h, w = (h - kh) // sh + 1, (w - kw) // sw + 1
    return h, w


def _kaiming_init(module: nn.Module) -> None:
    # av_nav's layer_init: kaiming-normal weights with the ReLU gain, zero bias.
    for layer in module.modules():
        if isinstance(layer, (nn.Conv2d, nn.Linear)):
            nn.init.kaiming_normal_(layer.weight, nn.init.calculate_gain("relu"))
            if layer.bias is not None:
                nn.init.zeros_(layer.bias)


def _three_conv(in_ch: int, size: Sequence[int], kernels: list[tuple[int, int]], strides: list[tuple[int, int]],
                channels: Sequence[int], out_size: int, what: str) -> nn.Sequential:
    h, w = conv_out(size, kernels, strides)
    if h < 1 or w < 1:
        raise ConfigError(f"{what} input {tuple(size)} is too small for the CNN (kernels {kernels}, strides {strides})")
    c1, c2, c3 = channels
    net = nn.Sequential(
        nn.Conv2d(in_ch, c1, kernels[0], strides[0]), nn.ReLU(True),
        nn.Conv2d(c1, c2, kernels[1], strides[1]), nn.ReLU(True),
        nn.Conv2d(c2, c3, kernels[2], strides[2]),  # av_nav: no ReLU after the last conv
        nn.Flatten(),
        nn.Linear(c3 * h * w, out_size), nn.ReLU(True),
    )
    _kaiming_init(net)
    return net


class VisualCNN(nn.Module):
    """av_nav VisualCNN: Conv 8×8/4 → 32, 4×4/2 → 64, 3×3/2 → 64, Linear → out, ReLU on RGB/255 ⊕ depth."""

    def __init__(self, obs_spec: ObsSpec, cfg: ModelConfig) -> None:
        super().__init__()
        self.use_rgb = cfg.visual in ("rgb", "rgbd")
        self.use_depth = cfg.visual in ("depth", "rgbd")
        for key, used in (("rgb", self.use_rgb), ("depth", self.use_depth)):
            if used and key not in obs_spec:
                raise ConfigError(f"config key 'model.visual': '{cfg.visual}' needs a '{key}' observation, "
                                  f"the environment gives {sorted(obs_spec)}")
        ref = obs_spec["rgb" if self.use_rgb else "depth"][0]
        in_ch = (3 if self.use_rgb else 0) + (int(obs_spec["depth"][0][2]) if self.use_depth else 0)
        self.cnn = _three_conv(in_ch, ref[:2], [(8, 8), (4, 4), (3, 3)], [(4, 4), (2, 2), (2, 2)],
                               cfg.conv_channels, cfg.visual_size, "visual")

    def forward(self, obs: Mapping[str, Tensor]) -> Tensor:
        parts = []
        if self.use_rgb:
            parts.append(obs["rgb"].float().permute(0, 3, 1, 2) / 255.0)
        if self.use_depth:
            parts.append(obs["depth"].float().permute(0, 3, 1, 2))
        return self.cnn(torch.cat(parts, dim=1))


class AudioCNN(nn.Module):
    """av_nav AudioCNN: same pattern, last conv stride 1; kernels (5,3,3) strides (2,2,1) when a side < 30."""

    def __init__(self, spec_shape: Sequence[int], cfg: ModelConfig) -> None:
        super().__init__()
        if min(spec_shape[0], spec_shape[1]) < 30:
            kernels, strides = [(5, 5), (3, 3), (3, 3)], [(2, 2), (2, 2), (1, 1)]
        else:
            kernels, strides = [(8, 8), (4, 4), (3, 3)], [(4, 4), (2, 2), (1, 1)]
        self.cnn = _three_conv(int(spec_shape[2]), spec_shape[:2], kernels, strides, cfg.conv_channels,
                               cfg.audio_size, "spectrogram")
        # ModelConfig.audio_shift / audio_scale (0.0 / 1.0: SoundSpaces' log1p values as they are)
        self.shift, self.scale = float(cfg.audio_shift), float(cfg.audio_scale)

    def forward(self, spectrogram: Tensor) -> Tensor:
        x = spectrogram.float().permute(0, 3, 1, 2)
        if self.shift != 0.0:
            x = x - self.shift
        return self.cnn(x if self.scale == 1.0 else x * self.scale)


class ObsEncoder(nn.Module):
    """Visual and audio CNNs and their fusion (concat or element-wise multiply) into one embedding."""

    def __init__(self, obs_spec: ObsSpec, cfg: ModelConfig) -> None:
        super().__init__()
        if "spectrogram" not in obs_spec:
            raise ConfigError(f"the environment gives no 'spectrogram' observation ({sorted(obs_spec)})")
        self.visual = VisualCNN(obs_spec, cfg) if cfg.visual != "none" else None
        self.audio = AudioCNN(obs_spec["spectrogram"][0], cfg)
        self.fusion = cfg.fusion if self.visual is not None else "audio"
        if self.fusion == "concat":
            self.out_size = cfg.visual_size + cfg.audio_size
        else:
            self.out_size = cfg.audio_size

    def forward(self, obs: Mapping[str, Tensor]) -> Tensor:
        a = self.audio(obs["spectrogram"])
        if self.visual is None:
            return a
        v = self.visual(obs)
        return torch.cat([v, a], dim=-1) if self.fusion == "concat" else v * a


class RecurrentCore(nn.Module):
    """One-layer GRU over (T, B, D) with episode-boundary masks (habitat's RNNStateEncoder unroll)."""

    def __init__(self, in_size: int, hidden_size: int) -> None:
        super().__init__()
        self.gru = nn.GRU(in_size, hidden_size, num_layers=1)
        for name, p in self.gru.named_parameters():
            if "weight" in name:
                nn.init.orthogonal_(p)
            else:
                nn.init.zeros_(p)

    def forward(self, x: Tensor, h0: Tensor, masks: Tensor) -> tuple[Tensor, Tensor]:
        """x (T, B, D), h0 (B, H), masks (T, B) → outputs (T, B, H), final state (B, H)."""
        T = x.shape[0]
        # Run cuDNN-sized chunks between the steps where any sequence resets.
        resets = ((masks[1:] == 0).any(dim=1).nonzero().squeeze(-1) + 1).tolist() if T > 1 else []
        bounds = [0] + resets + [T]
        h = h0.unsqueeze(0)
        outs = []
        for s, e in zip(bounds[:-1], bounds[1:]):
            h = h * masks[s].view(1, -1, 1)
            out, h = self.gru(x[s:e], h)
            outs.append(out)
        return torch.cat(outs, dim=0), h.squeeze(0)


def _flat(obs: Mapping[str, Tensor], keys: Sequence[str]) -> tuple[dict[str, Tensor], int, int]:
    first = obs[keys[0]]
    T, B = first.shape[:2]
    return {k: obs[k].reshape(T * B, *obs[k].shape[2:]) for k in keys}, T, B


def _linear(in_f: int, out_f: int, gain: float) -> nn.Linear:
    layer = nn.Linear(in_f, out_f)
    nn.init.orthogonal_(layer.weight, gain=gain)
    nn.init.zeros_(layer.bias)
    return layer


class AgentNet(nn.Module):
    """The navigating agent ω: encoders → GRU → actor Linear(H→4, orthogonal gain 0.01) and critic Linear(H→1)."""

    is_recurrent = True

    def __init__(self, obs_spec: ObsSpec, cfg: ModelConfig, num_actions: int = 4) -> None:
        super().__init__()
        self.cfg = cfg
        self.hidden_size = cfg.hidden_size
        self.encoder = ObsEncoder(obs_spec, cfg)
        self.obs_keys = [k for k in ("rgb", "depth", "spectrogram") if k in obs_spec]
        self.core = RecurrentCore(self.encoder.out_size, cfg.hidden_size)
        self.actor = _linear(cfg.hidden_size, num_actions, 0.01)
        self.critic = _linear(cfg.hidden_size, 1, 1.0)

    def initial_hidden(self, batch: int, device: torch.device | str = "cpu") -> Tensor:
        return torch.zeros(batch, self.hidden_size, device=device)

    def forward(self, obs: Mapping[str, Tensor], hidden: Tensor, masks: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """obs (T, B, ...) → logits (T, B, A), value (T, B), final hidden (B, H)."""
        flat, T, B = _flat(obs, self.obs_keys)
        x = self.encoder(flat).view(T, B, -1)
        out, h = self.core(x, hidden, masks)
        return self.actor(out), self.critic(out).squeeze(-1), h


def audio_live(agent: nn.Module, obs: Mapping[str, Tensor]) -> float | None:
    """Fraction of the agent's audio-embedding units that fire on at least one step of ``obs`` (T, B, ...); None
    for a net without an audio CNN. 0.0 is a deaf agent: the ReLU after the audio CNN's last Linear passes no
    gradient, so the units never come back and the policy goes on from vision alone (seed 1 on data/heldout)."""
    audio = getattr(getattr(agent, "encoder", None), "audio", None)
    if not isinstance(audio, AudioCNN) or "spectrogram" not in obs:
        return None
    spec = obs["spectrogram"]
    with torch.no_grad():
        emb = audio(spec.reshape(-1, *spec.shape[2:]))
    return float((emb > 0).any(dim=0).float().mean())


class AttackerNet(nn.Module):
    """One sound attacker ν: own encoders and GRU; actors pos/vol/cat and one critic per head.

    The GRU input is the observation embedding, optionally ⊕ embeddings of the previous (pos, vol, cat) action and
    ⊕ an attacker-id one-hot (shared-weights mode).
    """

    is_recurrent = True

    def __init__(self, obs_spec: ObsSpec, cfg: ModelConfig, head_sizes: Mapping[str, int], num_ids: int = 0) -> None:
        super().__init__()
        self.cfg = cfg
        self.hidden_size = cfg.hidden_size
        self.head_sizes = {h: int(head_sizes[h]) for h in HEADS}
        self.num_ids = num_ids
        self.encoder = ObsEncoder(obs_spec, cfg)
        self.obs_keys = [k for k in ("rgb", "depth", "spectrogram") if k in obs_spec]
        in_size = self.encoder.out_size + num_ids
        if cfg.attacker_prev_action:
            # index n is "no previous action" (start of an episode)
            self.prev_embed = nn.ModuleList(nn.Embedding(self.head_sizes[h] + 1, cfg.prev_action_embed) for h in HEADS)
            in_size += 3 * cfg.prev_action_embed
        else:
            self.prev_embed = None
        self.core = RecurrentCore(in_size, cfg.hidden_size)
        self.actors = nn.ModuleDict({h: _linear(cfg.hidden_size, self.head_sizes[h], 0.01) for h in HEADS})
        self.critics = nn.ModuleDict({h: _linear(cfg.hidden_size, 1, 1.0) for h in HEADS})

    def forward(self, obs: Mapping[str, Tensor], hidden: Tensor, masks: Tensor, prev_action: Tensor | None = None,
                attacker_id: Tensor | None = None) -> tuple[dict[str, Tensor], Tensor, Tensor]:
        """obs (T, B, ...), hidden (B, H), masks (T, B), prev_action (T, B, 3) int64 (-1 = none),
        attacker_id (B,) int64 → logits {head: (T, B, n_head)}, values (T, B, 3) in HEADS order, hidden (B, H)."""
        flat, T, B = _flat(obs, self.obs_keys)
        parts = [self.encoder(flat).view(T, B, -1)]
        if self.prev_embed is not None:
            if prev_action is None:
                prev_action = torch.full((T, B, 3), -1, dtype=torch.long, device=parts[0].device)
            for i, h in enumerate(HEADS):
                idx = prev_action[..., i].long()
                idx = torch.where(idx < 0, torch.full_like(idx, self.head_sizes[h]), idx)
                parts.append(self.prev_embed[i](idx))
        if self.num_ids:
            if attacker_id is None:
                raise ValueError("shared attacker network needs attacker_id")
            onehot = nn.functional.one_hot(attacker_id.long(), self.num_ids).float()
            parts.append(onehot.unsqueeze(0).expand(T, B, self.num_ids))
        out, h = self.core(torch.cat(parts, dim=-1), hidden, masks)
        logits = {k: self.actors[k](out) for k in HEADS}
        values = torch.cat([self.critics[k](out) for k in HEADS], dim=-1)
        return logits, values, h


class AttackerPolicy(nn.Module):
    """N attackers over tensors with an attacker axis: hidden (B, N, H), prev_action (T, B, N, 3).

    ``sharing='separate'`` keeps one :class:`AttackerNet` per attacker; ``'shared'`` runs one net over the B·N
    sequences with an attacker-id one-hot input.
    """

    is_recurrent = True

    def __init__(self, obs_spec: ObsSpec, cfg: ModelConfig, head_sizes: Mapping[str, int], num_attackers: int = 1) -> None:
        super().__init__()
        if num_attackers < 1:
            raise ConfigError("an attacker policy needs num_attackers >= 1")
        self.num_attackers = num_attackers
        self.hidden_size = cfg.hidden_size
        self.head_sizes = {h: int(head_sizes[h]) for h in HEADS}
        self.shared = cfg.attacker_sharing == "shared" and num_attackers > 1
        n_nets = 1 if self.shared else num_attackers
        self.nets = nn.ModuleList(
            AttackerNet(obs_spec, cfg, head_sizes, num_ids=num_attackers if self.shared else 0) for _ in range(n_nets))
        # categories the env lets the attacker emit (VectorEnv.cat_allowed); others get probability 0
        self.register_buffer("cat_allowed", torch.ones(self.head_sizes["cat"], dtype=torch.bool))

    def set_category_mask(self, allowed: Tensor | np.ndarray) -> None:
        allowed = torch.as_tensor(np.asarray(allowed, dtype=bool))
        if allowed.shape != self.cat_allowed.shape or not bool(allowed.any()):
            raise ConfigError(f"category mask needs {self.head_sizes['cat']} entries with at least one allowed")
        self.cat_allowed.copy_(allowed)

    def _mask_cat(self, logits: dict[str, Tensor]) -> dict[str, Tensor]:
        if bool(self.cat_allowed.all()):
            return logits
        return {**logits, "cat": logits["cat"].masked_fill(~self.cat_allowed, -1e9)}

    def initial_hidden(self, batch: int, device: torch.device | str = "cpu") -> Tensor:
        return torch.zeros(batch, self.num_attackers, self.hidden_size, device=device)

    def forward(self, obs: Mapping[str, Tensor], hidden: Tensor, masks: Tensor, prev_action: Tensor | None = None
                ) -> tuple[dict[str, Tensor], Tensor, Tensor]:
        """→ logits {head: (T, B, N, n)}, values (T, B, N, 3), hidden (B, N, H)."""
        N = self.num_attackers
        T, B = masks.shape
        if self.shared:
            rep = {k: v.unsqueeze(2).expand(T, B, N, *v.shape[2:]).reshape(T, B * N, *v.shape[2:]) for k, v in obs.items()}
            ids = torch.arange(N, device=masks.device).repeat(B)
            pa = prev_action.reshape(T, B * N, 3) if prev_action is not None else None
            m = masks.unsqueeze(2).expand(T, B, N).reshape(T, B * N)
            logits, values, h = self.nets[0](rep, hidden.reshape(B * N, -1), m, pa, ids)
            return (self._mask_cat({k: v.view(T, B, N, -1) for k, v in logits.items()}), values.view(T, B, N, 3),
                    h.view(B, N, -1))
        outs = [net(obs, hidden[:, i], masks, prev_action[:, :, i] if prev_action is not None else None)
                for i, net in enumerate(self.nets)]
        logits = self._mask_cat({k: torch.stack([o[0][k] for o in outs], dim=2) for k in HEADS})
        return logits, torch.stack([o[1] for o in outs], dim=2), torch.stack([o[2] for o in outs], dim=1)


class MLPPolicy(nn.Module):
    """Feed-forward actor-critic for vector observations (CleanRL's 64-64 tanh MLPs); same interface, H = 0."""

    is_recurrent = False
    hidden_size = 0

    def __init__(self, obs_dim: int, num_actions: int, hidden: int = 64, obs_key: str = "obs") -> None:
        super().__init__()
        self.obs_key = obs_key
        g = math.sqrt(2)
        self.actor_body = nn.Sequential(_linear(obs_dim, hidden, g), nn.Tanh(), _linear(hidden, hidden, g), nn.Tanh())
        self.critic_body = nn.Sequential(_linear(obs_dim, hidden, g), nn.Tanh(), _linear(hidden, hidden, g), nn.Tanh())
        self.actor = _linear(hidden, num_actions, 0.01)
        self.critic = _linear(hidden, 1, 1.0)

    def initial_hidden(self, batch: int, device: torch.device | str = "cpu") -> Tensor:
        return torch.zeros(batch, 0, device=device)

    def forward(self, obs: Mapping[str, Tensor], hidden: Tensor, masks: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        x = obs[self.obs_key].float()
        return self.actor(self.actor_body(x)), self.critic(self.critic_body(x)).squeeze(-1), hidden


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def obs_spec_of(arrays: Mapping[str, np.ndarray], batch_dims: int = 1) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """An obs_spec from example arrays with ``batch_dims`` leading batch axes."""
    return {k: (tuple(v.shape[batch_dims:]), v.dtype) for k, v in arrays.items()}


# --------------------------------------------------------------------------------------------- on the wire

F16_MAX = 65504.0  # largest finite float16


def module_arrays(module: nn.Module, wire_dtype: str = "float32") -> dict[str, np.ndarray]:
    """A module's state dict as contiguous CPU numpy arrays (bfloat16, absent from numpy, travels as float32).

    On CPU the arrays are views of the live parameters (no copy): encode them before the next update.
    ``wire_dtype="float16"`` (``dist.weights_dtype``) narrows every float32 entry whose values fit float16 (finite,
    |x| <= 65504; an entry that does not stays float32), halving the broadcast; receivers widen on load."""
    if wire_dtype not in ("float32", "float16"):
        raise ConfigError(f"weights wire dtype {wire_dtype!r} must be float32 or float16")
    out: dict[str, np.ndarray] = {}
    for name, t in module.state_dict().items():
        t = t.detach()
        if t.dtype == torch.bfloat16:
            t = t.float()
        if wire_dtype == "float16" and t.dtype == torch.float32 and t.numel():
            lo, hi = torch.aminmax(t)  # one pass; NaN or a value beyond +-65504 keeps the entry float32
            if bool(lo >= -F16_MAX) and bool(hi <= F16_MAX):
                t = t.to(torch.float16)  # torch's conversion: ~10x numpy's astype on this machine
        out[name] = t.cpu().contiguous().numpy()
    return out


def template(module: nn.Module) -> dict[str, tuple[tuple[int, ...], str]]:
    """The (shape, dtype) of every entry, for ``wire.decode(..., template={net: template(module)})``."""
    return {k: (tuple(a.shape), a.dtype.name) for k, a in module_arrays(module).items()}


def load_arrays(module: nn.Module, arrays: Mapping[str, np.ndarray]) -> None:
    """Copy received arrays into ``module`` in place (same device/dtype as its parameters); a name or shape
    mismatch raises WireError so a worker rejects weights of another architecture instead of crashing."""
    state = module.state_dict()
    missing, extra = sorted(set(state) - set(arrays)), sorted(set(arrays) - set(state))
    if missing or extra:
        raise WireError("missing_field" if missing else "bad_field",
                        f"weights do not fit the model: missing {missing[:5]}, unexpected {extra[:5]}")
    with torch.no_grad(), warnings.catch_warnings():
        # np.frombuffer views (into the payload) are read-only; torch warns on wrapping them, but copy_ only reads
        # the source, so wrapping without a writable copy is safe: one copy payload -> parameter, with any dtype
        # widening (float16 on the wire) done inside that copy.
        warnings.filterwarnings("ignore", message="The given NumPy array is not writable")
        for name, dst in state.items():
            src = arrays[name]
            if tuple(src.shape) != tuple(dst.shape):
                raise WireError("shape", f"weights[{name}]: shape {tuple(src.shape)} != model {tuple(dst.shape)}")
            if src.dtype not in DTYPES.values():
                raise WireError("dtype", f"weights[{name}]: dtype {src.dtype} not allowed")
            dst.copy_(torch.as_tensor(np.asarray(src)), non_blocking=False)
