"""RGB pictures of one world: entities as discs, seen from above.

A 3-D world is drawn as its x–y projection; height is shown by the disc's
brightness. The view is centred on the origin and spans the farthest entity, as
mpe2's renderer does.
"""

from __future__ import annotations

import numpy as np
from PIL import Image, ImageDraw

from torchrl_safe_marl.envs.scenarios import Scenario
from torchrl_safe_marl.envs.world import World


def render_world(
    world: World, scenario: Scenario, env_index: int = 0, size: int = 480
) -> np.ndarray:
    """Picture of world ``env_index`` as an ``[size, size, 3]`` uint8 array."""
    if not 0 <= env_index < world.num_envs:
        raise ValueError(f"env_index={env_index} out of range for {world.num_envs} worlds")
    pos = world.pos[env_index]  # [E, D]
    radius = world.entities.size
    extent = max(float(np.max(np.abs(pos[:, :2]) + radius[:, None])), 1.0) * 1.1
    scale = size / (2.0 * extent)
    colors = scenario.entity_colors(world)  # [E, 3]
    if world.dim_p == 3:
        height = np.clip(pos[:, 2] / extent, -1.0, 1.0)
        colors = np.clip(colors * (1.0 + 0.4 * height[:, None]), 0.0, 1.0)
    image = Image.new("RGB", (size, size), (255, 255, 255))
    draw = ImageDraw.Draw(image)
    # Landmarks and obstacles first, agents on top.
    order = list(range(world.n_agents, world.n_entities)) + list(range(world.n_agents))
    for entity in order:
        x = (pos[entity, 0] + extent) * scale
        y = (extent - pos[entity, 1]) * scale  # image rows grow downwards
        r = max(radius[entity] * scale, 1.5)
        fill = tuple(int(255 * c) for c in colors[entity])
        draw.ellipse([x - r, y - r, x + r, y + r], fill=fill, outline=(0, 0, 0))
    return np.asarray(image)
