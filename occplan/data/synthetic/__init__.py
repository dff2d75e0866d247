"""Synthetic driving world written in the real Occ3D / VAD info format."""

from occplan.data.synthetic.config import SCENARIO_KINDS, SynthConfig
from occplan.data.synthetic.generate import GeneratedScene, generate_dataset, generate_scene

__all__ = ["SCENARIO_KINDS", "GeneratedScene", "SynthConfig", "generate_dataset", "generate_scene"]
