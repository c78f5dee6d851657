"""A small preset on the mp3d-like fast path (numpy image sources, kept ray-tracing room, -45 dB / 0.375 s, µ-law)."""

from __future__ import annotations

from saavn_common.data.generate.presets import get_preset

EPISODES = {"train_telephone": 20, "val_telephone": 4, "test_telephone": 4, "train_multiple": 20, "val_multiple": 4,
            "test_multiple_unheard": 4}

# two 5 x 4 m houses (~20 nodes each), scenes shared by the splits as in tiny: seconds on one core
FAST_SMALL = get_preset("mp3d-like").with_(num_scenes=2, house_cells=((5, 5), (4, 4)), min_room_cells=2,
                                           max_room_cells=4, notch_prob=0.0, obs_size=32, scene_splits=(0, 0, 0),
                                           episodes=EPISODES)
