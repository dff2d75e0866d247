"""What the episode loop needs of a world: step it with the ego's state, render what the
ego sees, report the road users and the map, and predict the agents (for the oracle).

Two worlds implement it: :class:`occplan.sim.synthetic.ReactiveSynthWorld` (the synthetic
scenes, agents reacting to the ego) and :class:`occplan.sim.replay.LogReplayWorld` (a
real-format log, agents replayed). Frames and conventions: :mod:`occplan.sim.frames`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np

from occplan.data.types import TrackedObjects
from occplan.metrics.episode import EpisodeMap


class World(ABC):
    """One scene, stepped at ``dt`` seconds from its start (step 0).

    The loop first replays the expert for ``takeover_step`` steps (so the ego has the
    history the planner needs), then drives the ego itself; ``num_steps`` is the last step
    the world can be stepped to.
    """

    name: str  # episode id
    kind: str  # scenario kind, or "log"
    dt: float  # [s]
    takeover_step: int
    num_steps: int

    @abstractmethod
    def reset(self) -> None:
        """Back to step 0 (a fresh copy of the scene's initial state)."""

    @abstractmethod
    def expert_state(self, step: int) -> np.ndarray:
        """(5,) rear-axle world x, y, yaw, v, steer of the expert (or the log) at ``step``."""

    @abstractmethod
    def step(self, ego: np.ndarray, replay_expert: bool = False) -> None:
        """Advance one step, the other road users reacting to the ego at ``ego`` (5,) (the
        state at the start of the step); ``replay_expert``: the ego is the expert itself
        (the world may then use its exact record of it)."""

    @abstractmethod
    def render(self, ego: np.ndarray) -> np.ndarray:
        """uint8 (X, Y, Z) Occ3D semantics seen from the rear-axle pose ``ego`` now."""

    @abstractmethod
    def agent_states(self) -> tuple[np.ndarray, np.ndarray]:
        """Box-centre (N, 4) x, y, yaw, speed of every road user now, and valid (N,) bool."""

    @abstractmethod
    def agent_info(self) -> tuple[np.ndarray, np.ndarray]:
        """agent_size (N, 2) length, width [m] and agent_type (N,) lidarseg index."""

    @abstractmethod
    def objects(self, ego: np.ndarray) -> TrackedObjects:
        """The road users the ego perceives now, in its current lidar frame (no futures)."""

    @abstractmethod
    def episode_map(self) -> EpisodeMap:
        """The route (world frame), drivable area, lanes and speed limit of the episode."""

    @abstractmethod
    def speed_limit(self) -> float | None:
        """[m/s] of the ego's road, or None."""

    @abstractmethod
    def predict_occupancy(self, ego: np.ndarray, num: int, every: int) -> np.ndarray:
        """(num, X, Y, Z) uint8: the world's own prediction of the scene at steps
        ``every, 2 every, ..`` from now, rendered in the CURRENT ego frame of ``ego`` (the
        oracle's privileged occupancy), the ego assumed to keep its speed and heading."""
