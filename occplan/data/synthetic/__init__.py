"""Synthetic driving world written in the real Occ3D / VAD info format."""

from occplan.data.synthetic.config import (
    DEFAULT_KINDS,
    MIXES,
    SCENARIO_KINDS,
    TRAFFIC_KINDS,
    URBAN_KINDS,
    SynthConfig,
    TrafficConfig,
    resolve_kinds,
)
from occplan.data.synthetic.generate import GeneratedScene, generate_dataset, generate_scene

__all__ = [
    "DEFAULT_KINDS",
    "MIXES",
    "SCENARIO_KINDS",
    "TRAFFIC_KINDS",
    "URBAN_KINDS",
    "GeneratedScene",
    "SynthConfig",
    "TrafficConfig",
    "generate_dataset",
    "generate_scene",
    "resolve_kinds",
]
