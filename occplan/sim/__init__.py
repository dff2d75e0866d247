"""Closed-loop simulation: the planner under test drives the ego (``occplan sim``).

>>> world = ReactiveSynthWorld(index=0, seed=1234, split="val", duration=8.0)
>>> trace = run_episode(world, planner, SimConfig(duration=8.0))   # an EpisodeTrace

Worlds: :class:`ReactiveSynthWorld` (synthetic scenes, agents reacting to the ego).
The loop, the tracking controller and the rows: ``docs/sim.md``.
"""

from occplan.sim.loop import EXPERT, PlannerFailure, PrivilegedPlanner, SimConfig, run_episode
from occplan.sim.synthetic import ReactiveSynthWorld
from occplan.sim.tracking import TrackerConfig
from occplan.sim.world import World

__all__ = ["EXPERT", "PlannerFailure", "PrivilegedPlanner", "ReactiveSynthWorld", "SimConfig",
           "TrackerConfig", "World", "run_episode"]
