"""A scripted fly-to-target velocity controller for the quadrotor swarm.

It reads the state keys ``(group, "position")``, ``(group, "velocity")`` and
``(group, "goal")`` (never the observation) and commands each drone straight at its
target, at full speed until within ``slow_radius`` of it and proportionally slower
inside: ``a = (goal − p)_xy / max(‖goal − p‖_xy, slow_radius)``. Alone it sends every
drone of the antipodal swap through the centre at once.

Behind a safety layer, drones that meet head-on are held still by it (each projection
cancels the command towards the other): a deadlock. A drone that flies slower than
``stall_speed`` while its command is a fraction of full speed adds ``turn`` times that
command to its right, so held drones circle each other to the right, as
traffic does; a drone in free flight, at speed, is never turned (the swap flown alone is
unchanged). Wang, Ames and Egerstedt (2017, "Safety barrier certificates for
collisions-free multirobot systems") resolve the swap's deadlocks by a perturbation
of the same kind.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase


class FlyToTarget(TensorDictModuleBase):
    """Writes ``(group, "action")`` ``[*, N, 2]``, each drone's command towards its target.

    Keyword Args:
        group: the agents' group.
        slow_radius: distance (m) inside which the command shrinks with the distance.
        turn: share of the command added to its right when the drone stalls (0: never).
        stall_speed: horizontal speed (m/s) below which a drone counts as held.

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({
        ...     ("agents", "position"): torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]]),
        ...     ("agents", "velocity"): torch.tensor([[1.0, 0.0, 0.0], [0.5, 0.0, 0.0]]),
        ...     ("agents", "goal"): torch.tensor([[2.0, 0.0, 1.0], [0.5, 0.0, 1.0]]),
        ... }, [])
        >>> FlyToTarget()(td)["agents", "action"]
        tensor([[1.0000, 0.0000],
                [0.5000, 0.0000]])
    """

    def __init__(
        self,
        *,
        group: str = "agents",
        slow_radius: float = 1.0,
        turn: float = 0.5,
        stall_speed: float = 0.2,
    ) -> None:
        super().__init__()
        for name, value in (("slow_radius", slow_radius), ("stall_speed", stall_speed)):
            if not value > 0:
                raise ValueError(f"{name} must be positive, got {value}")
        if turn < 0:
            raise ValueError(f"turn must be non-negative, got {turn}")
        self.slow_radius = float(slow_radius)
        self.turn = float(turn)
        self.stall_speed = float(stall_speed)
        self.in_keys = [(group, "position"), (group, "velocity"), (group, "goal")]
        self.out_keys = [(group, "action")]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        position, velocity, goal = (tensordict.get(key) for key in self.in_keys)
        offset = (goal - position)[..., :2]  # [*, N, 2]
        distance = offset.norm(dim=-1, keepdim=True)  # [*, N, 1]
        command = offset / distance.clamp_min(self.slow_radius)
        speed = velocity[..., :2].norm(dim=-1, keepdim=True)
        stalled = (1.0 - speed / self.stall_speed).clamp_min(0.0)  # 1 at rest, 0 at speed
        far = (distance >= self.slow_radius).to(command.dtype)  # not turning at the target
        right = torch.stack([command[..., 1], -command[..., 0]], dim=-1)
        action = (command + self.turn * stalled * far * right).clamp(-1.0, 1.0)
        tensordict.set(self.out_keys[0], action)
        return tensordict
