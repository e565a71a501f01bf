"""RGB pictures of particle worlds: entities as discs, seen from above.

A 3-D world is drawn as its x–y projection; height is shown by the disc's
brightness. The view is centred on the origin and spans the farthest entity, as
mpe2's renderer does.
"""

from __future__ import annotations

import numpy as np
from PIL import Image, ImageDraw

from torchrl_safe_marl.envs.scenarios import Scenario
from torchrl_safe_marl.envs.world import World


def render_frame(
    positions: np.ndarray,
    sizes: np.ndarray,
    colors: np.ndarray,
    n_agents: int,
    size: int = 480,
    extent: float | None = None,
) -> np.ndarray:
    """Picture of one world state as an ``[size, size, 3]`` uint8 array.

    Args:
        positions: entity positions ``[E, D]``, agents first.
        sizes: entity radii ``[E]``.
        colors: RGB colours in ``[0, 1]``, ``[E, 3]``.
        n_agents: number of agents (drawn on top).
        size: image side in pixels.
        extent: half-width of the view; by default it spans every entity.
    """
    if extent is None:
        extent = max(float(np.max(np.abs(positions[:, :2]) + sizes[:, None])), 1.0) * 1.1
    scale = size / (2.0 * extent)
    if positions.shape[-1] == 3:
        height = np.clip(positions[:, 2] / extent, -1.0, 1.0)
        colors = np.clip(colors * (1.0 + 0.4 * height[:, None]), 0.0, 1.0)
    image = Image.new("RGB", (size, size), (255, 255, 255))
    draw = ImageDraw.Draw(image)
    n_entities = len(positions)
    for entity in [*range(n_agents, n_entities), *range(n_agents)]:  # agents on top
        x = (positions[entity, 0] + extent) * scale
        y = (extent - positions[entity, 1]) * scale  # image rows grow downwards
        r = max(sizes[entity] * scale, 1.5)
        fill = tuple(int(255 * c) for c in colors[entity])
        draw.ellipse([x - r, y - r, x + r, y + r], fill=fill, outline=(0, 0, 0))
    return np.asarray(image)


def render_world(
    world: World, scenario: Scenario, env_index: int = 0, size: int = 480
) -> np.ndarray:
    """Picture of world ``env_index`` of a batched world."""
    if not 0 <= env_index < world.num_envs:
        raise ValueError(f"env_index={env_index} out of range for {world.num_envs} worlds")
    return render_frame(
        world.pos[env_index],
        world.entities.size,
        scenario.entity_colors(world),
        world.n_agents,
        size,
    )
