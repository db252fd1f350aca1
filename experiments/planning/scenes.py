"""The planning experiments' scenes: the format and the paper's shipped scenes of `sim_hw.scene`, re-exported.

`load_scene("swap_rooms")` finds a shipped scene by name, `load_scene("my.toml")` reads a file; `resolve("all")`
gives the paper's five evaluation scenes.
"""

from __future__ import annotations

from sim_hw.scene import (
    OPTIONAL,
    PAPER_SCENES,
    Obstacle,
    Scene,
    SceneError,
    load_scene,
    parse_scene,
    read_scene,
    resolve,
    scene_names,
)

__all__ = [
    "OPTIONAL",
    "PAPER_SCENES",
    "Obstacle",
    "Scene",
    "SceneError",
    "load_scene",
    "parse_scene",
    "read_scene",
    "resolve",
    "scene_names",
]
