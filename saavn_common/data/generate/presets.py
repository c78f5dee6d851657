"""Generator presets: what each named data set looks like (sizes, rates, acoustics and episode counts)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from ...errors import UserError

# Mesh-frame height of the points above the floor: SoundSpaces converts mesh z to simulator y as z - offset, so the
# points sit this high (the listener's ear height) and simulator y of a node is 0.
Y_OFFSET = {"replica": 1.5528907, "mp3d": 1.5}
SPLITS = ("train_telephone", "val_telephone", "test_telephone", "train_multiple", "val_multiple",
          "test_multiple_unheard")


@dataclass(frozen=True)
class Preset:
    name: str
    dataset: str                      # "replica" | "mp3d": the folder name and coordinate convention
    sample_rate: int                  # RIR sample rate (Hz)
    grid_size: float                  # navigable lattice spacing (m)
    obs_size: int                     # rendered RGB/depth side (pixels)
    num_scenes: int
    house_cells: tuple[tuple[int, int], tuple[int, int]]  # ((min, max) lattice cells along x, (min, max) along y)
    min_room_cells: int               # smallest room side in lattice cells
    max_room_cells: int               # rooms larger than this are split again
    notch_prob: float                 # chance of cutting a corner room away (L-shaped houses)
    wall_height: float                # floor to ceiling (m)
    ism_order: int                    # image-source reflection order
    scene_splits: tuple[int, int, int]  # scenes in (train, val, test); tiny reuses scenes: (0, 0, 0)
    episodes: dict[str, int] = field(default_factory=dict)  # split -> episodes per scene
    min_component: int = 4            # connected components smaller than this are removed from the graph
    # How the RIRs are made and stored (recorded per scene in saavn_floorplan.json, so lazy synthesis and
    # `saavn data rirs` reproduce them): tiny keeps pyroomacoustics' ISM, 2000 rays, -60 dB and float32, so its
    # RIRs are byte-identical to acoustics model v2 before these knobs existed.
    ism: str = "pra"                  # image sources: "pra" (pyroomacoustics, any order) or "numpy" (fastism, order <= 2)
    rt_rays: int = 2000               # ray-tracing rays for the diffuse tail
    tail_db: float = -60.0            # trim each RIR where the energy still to come is below this (dB re total)
    max_rir_s: float = 0.0            # cap on RIR length in seconds (faded out over 10 ms); 0 = no cap
    rir_format: str = "f32"           # "f32": float32 wav; "ulaw": compact µ-law wav (saavn_common/data/rirfile.py)
    # lazy trees: environments get a background synthesis process and play only where RIRs exist (never waiting,
    # but which episode/attacker move happens then depends on timing); off = the old synchronous, exact behaviour
    background_rirs: bool = False

    @property
    def reuse_scenes(self) -> bool:
        return self.scene_splits == (0, 0, 0)

    def scene_names(self) -> list[str]:
        stem = self.name.replace("-", "_")
        return [f"{stem}_{i:02d}" for i in range(self.num_scenes)]

    def with_(self, **changes) -> "Preset":
        """A modified copy (tests use a smaller data set with the same code path)."""
        return dataclasses.replace(self, **changes)


_TINY_EPISODES = {"train_telephone": 40, "val_telephone": 8, "test_telephone": 8,
                  "train_multiple": 40, "val_multiple": 8, "test_multiple_unheard": 8}

PRESETS: dict[str, Preset] = {
    "tiny": Preset(
        name="tiny", dataset="mp3d", sample_rate=16000, grid_size=1.0, obs_size=64, num_scenes=3,
        house_cells=((5, 6), (4, 4)), min_room_cells=2, max_room_cells=4, notch_prob=0.0, wall_height=2.6,
        ism_order=3, scene_splits=(0, 0, 0), episodes=_TINY_EPISODES),
    "replica-like": Preset(
        name="replica-like", dataset="replica", sample_rate=44100, grid_size=0.5, obs_size=128, num_scenes=18,
        house_cells=((10, 14), (7, 10)), min_room_cells=5, max_room_cells=9, notch_prob=0.3, wall_height=2.7,
        ism_order=3, scene_splits=(9, 4, 5),
        episodes={"train_telephone": 1000, "val_telephone": 50, "test_telephone": 200,
                  "train_multiple": 1000, "val_multiple": 50, "test_multiple_unheard": 200},
        background_rirs=True),
    "mp3d-like": Preset(
        name="mp3d-like", dataset="mp3d", sample_rate=16000, grid_size=1.0, obs_size=128, num_scenes=12,
        house_cells=((16, 20), (12, 15)), min_room_cells=3, max_room_cells=7, notch_prob=0.4, wall_height=2.8,
        ism_order=2, scene_splits=(8, 2, 2),
        episodes={"train_telephone": 2000, "val_telephone": 50, "test_telephone": 500,
                  "train_multiple": 2000, "val_multiple": 50, "test_multiple_unheard": 500},
        # the fast trade (docs/data.md, bench/rir_synthesis.py): the same image sources in numpy and the same
        # ray-traced tail (2000 rays, room kept per scene), RIRs trimmed at -45 dB and capped at 0.375 s (3 disk
        # blocks as µ-law), stored as µ-law
        ism="numpy", rt_rays=2000, tail_db=-45.0, max_rir_s=0.375, rir_format="ulaw", background_rirs=True),
    # heldout: the paper's setting (train on some scenes, select on others, test on still others) at a size this
    # 2-core machine trains in well under an hour per run. 24 houses split by scene like SoundSpaces (14/4/6 ≈
    # 58/17/25 %), ~40-70 nodes each so that the random baseline with perfect stopping stays near SR 0.2 on test
    # (tiny's 24-node houses: 0.57), 1 020 distinct test episodes (170 per test scene) and 208 validation episodes
    # (52 per val scene). RIRs by the mp3d-like fast path (numpy image sources of order 2, -45 dB, 0.375 s, µ-law):
    # 24 houses at ~1 s per source, about 20 minutes for the whole tree on 2 cores, ~2.3 GB.
    "heldout": Preset(
        name="heldout", dataset="mp3d", sample_rate=16000, grid_size=1.0, obs_size=64, num_scenes=24,
        house_cells=((7, 9), (6, 7)), min_room_cells=2, max_room_cells=4, notch_prob=0.3, wall_height=2.6,
        ism_order=2, scene_splits=(14, 4, 6),
        episodes={"train_telephone": 1000, "val_telephone": 52, "test_telephone": 170,
                  "train_multiple": 1000, "val_multiple": 52, "test_multiple_unheard": 170},
        ism="numpy", rt_rays=2000, tail_db=-45.0, max_rir_s=0.375, rir_format="ulaw"),
}


def get_preset(name: str | Preset) -> Preset:
    if isinstance(name, Preset):
        return name
    try:
        return PRESETS[name]
    except KeyError:
        raise UserError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}") from None
