"""Configuration of the two-player navigation environment and of its sound attacker(s)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar, Literal

from ..errors import ConfigError

HeadMode = Literal["learned", "random", "fix"]
HEADS = ("pos", "vol", "cat")
NUM_VOLUMES = 11  # alpha in {0.0, 0.1, ..., 1.0}


@dataclass
class AttackerConfig:
    pos: HeadMode = "random"
    """position head: learned (policy action), random (uniform motion each step), fix (random start, then a constant action)"""
    vol: HeadMode = "random"
    """volume head: learned, random (uniform each step) or fix (the constant vol_fix)"""
    cat: HeadMode = "random"
    """category head: learned, random (uniform over the category pool each step) or fix (the constant cat_fix)"""
    vol_motion: Literal["skipping", "sliding"] = "skipping"
    """skipping: any volume level each step; sliding: the next level is within ±0.1 of the current one"""
    slide_head: Literal["step", "level"] = "step"
    """a sliding volume head's actions. step (DEFAULT, the paper's sliding mode): 3 actions {v−0.1, v, v+0.1}
    (0 down, 1 stay, 2 up), clamped at 0 and 1; random = uniform over the 3. level (saavn before, and what a saved
    config without this key loads as): the 11 levels, clamped to within ±0.1; random = uniform over the in-range
    neighbours. A skipping head always has the 11 levels"""
    cat_head: Literal["heard", "all", "heard+goal"] = "heard"
    """the sounds a learned category head chooses among (its size |A^cat|). heard (DEFAULT): the bank without the
    goal sound and the held-out 'unheard' sounds = the training pool of cat_pool 'heard' (101 on the SoundSpaces
    1.0 release: 102 clips − telephone; 83 on the generated trees: 102 − telephone − 18 unheard; docs/data.md).
    all: every clip (saavn before; pair it with cat_pool=all to train over every sound). heard+goal: heard and the
    goal sound (the paper's A^cat lists 'telephone'; pair it with cat_pool=heard+goal). Where the env's pool is
    outside the head (cat_pool=unheard evaluation) action i plays pool[i mod |pool|]"""
    pos_fix_action: int = 0
    """the constant motion of a fixed-position attacker (0 stay, 1 forward, 2 left, 3 right)"""
    vol_fix: float = 0.1
    """volume alpha of a fixed-volume attacker (rounded to the 0.1 grid)"""
    cat_fix: str = ""
    """sound of a fixed-category attacker; empty = the first 'person' voice of the bank, else the first pooled sound"""
    cat_pool: Literal["all", "heard", "unheard", "heard+goal"] = "heard"
    """categories the attacker may emit. DEFAULT heard = the bank without the goal sound (the manifest's
    'telephone', else a clip named telephone) and without the held-out 'unheard' sounds: the paper's attacker sounds
    are "unseen in training" by the agent's goal. all = every clip (the default before the SoundSpaces-exact change,
    and what a saved config without this key loads as); unheard = only the held-out sounds (unseen-category eval);
    heard+goal = heard and the goal's own sound (the strongest decoy: the paper's A^cat includes 'telephone')"""
    unheard: list[str] = field(default_factory=list)
    """explicit held-out categories (default: the sound bank's 'unheard' list from the data manifest)"""

    _ranges: ClassVar[dict[str, tuple]] = {"pos_fix_action": (0, 3), "vol_fix": (0.0, 1.0)}

    @property
    def vol_fix_index(self) -> int:
        return int(round(self.vol_fix * (NUM_VOLUMES - 1)))

    def validate(self) -> None:
        for h in HEADS:
            if getattr(self, h) not in ("learned", "random", "fix"):
                raise ConfigError(f"config key 'attacker.{h}': {getattr(self, h)!r} is not learned/random/fix")

    @classmethod
    def parse(cls, spec: str) -> "AttackerConfig":
        """``pos=random,vol=fix,cat=learned,vol_motion=sliding,vol_fix=0.9,cat_fix=person6`` → AttackerConfig."""
        from .. import config as cfgmod

        data: dict[str, object] = {}
        for item in filter(None, (p.strip() for p in spec.split(","))):
            if "=" not in item:
                raise ConfigError(f"attacker spec item '{item}' must look like key=value (e.g. pos=random)")
            k, v = item.split("=", 1)
            data[k.strip()] = cfgmod._parse_scalar(v.strip()) if k.strip() in ("pos_fix_action", "vol_fix") \
                else v.strip()
        return cfgmod.from_dict(cls, data, prefix="attacker.")


@dataclass
class AudioConfig:
    """How the source clips become the spectrogram observation. Defaults = SoundSpaces 1.0 (docs/evaluation.md
    'SoundSpaces-exact inputs'); a saved run config without these keys loads with the earlier saavn values
    (run_config.LEGACY_KEYS), so old checkpoints evaluate as they were trained."""

    amplitude: Literal["pcm", "unit"] = "pcm"
    """pcm: the clip's raw sample values, as scipy.io.wavfile.read returns them (int16 scale, ±32767, for 16-bit
    PCM; float clips as stored) through convolution, STFT and log1p, as SoundSpaces 1.0 (simulator.py
    _load_sound_sources). unit: integer PCM divided by its dtype's maximum first (saavn before; float clips are the
    same either way). RIRs are float32 in SoundSpaces and in every saavn tree and are used as stored"""
    resample: Literal["fft", "poly"] = "fft"
    """clips whose rate differs from the dataset's (44.1 kHz clips, 16 kHz mp3d): fft = scipy.signal.resample
    (SoundSpaces 1.0); poly = scipy.signal.resample_poly (saavn before)"""
    stft_pad: Literal["reflect", "constant"] = "reflect"
    """edge padding of the centred STFT frames: reflect = librosa.stft's default before librosa 0.10 (SoundSpaces
    1.0 ran librosa 0.7/0.8, unpinned, 2020); constant = zeros (librosa >= 0.10's default, saavn before)"""


@dataclass
class EnvConfig:
    max_steps: int = 500
    """episode step limit (SoundSpaces: 500)"""
    slack_reward: float = -0.01
    """reward added every step (time penalty)"""
    distance_reward_scale: float = 1.0
    """scale of the geodesic progress reward (previous − current distance to goal, metres)"""
    success_reward: float = 10.0
    """reward for STOP on the goal node"""
    depth: bool = True
    """observe the depth image"""
    rgb: bool = False
    """observe the RGB image"""
    depth_noise_std: float = 0.0
    """std of zero-mean Gaussian noise added to depth (robustness eval), clipped to [0, 1]"""
    blind: bool = False
    """blind agent: visual observations are zeros (same shapes, so a trained policy can be evaluated blind)"""
    num_attackers: int = 0
    """number of sound attackers (0 = the clean environment)"""
    attacker: AttackerConfig = field(default_factory=AttackerConfig)
    """head modes shared by every attacker (each attacker has its own heads and state)"""
    episode_order: Literal["shuffle", "sequential"] = "shuffle"
    """shuffle: each env samples episodes at random; sequential: env i plays episodes i, i+K, ... in file order"""
    audio_cache_mb: int = 256
    """byte bound of the audio cache (RIR/sound spectra, heard waveforms, complex STFTs), shared by a VectorEnv"""
    audio: AudioConfig = field(default_factory=AudioConfig)
    """clip amplitude, resampling and STFT padding (see AudioConfig; defaults = SoundSpaces 1.0)"""
    render_batch: int = 4
    """envs of a VectorEnv whose spectrograms share one FFT pass (batched convolution and STFT); 0 = one env at a
    time, the path of earlier commits. Observations are bit-identical either way; only speed and memory differ"""

    _ranges: ClassVar[dict[str, tuple]] = {"max_steps": (1, None), "depth_noise_std": (0.0, None),
                                           "num_attackers": (0, 16), "audio_cache_mb": (1, None),
                                           "render_batch": (0, 1024)}
