"""Procedural synthetic scenes for ConDo, written in the 7-Scenes layout plus condo.json.

Stages (each a small module with a ``default_conf``): textures -> world -> trajectory ->
conditions -> render -> pipeline. Entry point: :func:`generate`.
"""

from .pipeline import generate, render_frame, stale_render
from .presets import INTRINSICS
from .presets import PRESETS as _PRESET_SPECS

PRESETS: tuple[str, ...] = tuple(_PRESET_SPECS)

__all__ = ["generate", "render_frame", "stale_render", "PRESETS", "INTRINSICS"]
