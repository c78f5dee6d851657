"""SoundSpaces 1.0 data layer: the loader (real and generated trees) and the procedural generator."""

from .loader import Episode, Scene, SoundBank, SoundSpacesData, load_graph, read_points

__all__ = ["Episode", "Scene", "SoundBank", "SoundSpacesData", "load_graph", "read_points"]
