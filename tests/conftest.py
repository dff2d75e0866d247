"""Shared pytest fixtures.

``synthetic_data``: a tiny synthetic val split (3 scenes x 14 frames, seed 0)
generated once per test session into a temporary directory, in the real
Occ3D / VAD info format. Scene kinds: stopped_vehicle, cut_in,
crossing_pedestrian (``occplan.data.synthetic.SCENARIO_KINDS`` order).

Hypothesis runs derandomized (profile ``deterministic``) unless HYPOTHESIS_PROFILE says
otherwise.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import pytest
from hypothesis import settings

# Property tests draw the same examples on every run (CI must not pass or fail by luck);
# HYPOTHESIS_PROFILE=explore draws fresh ones (with MPC_EXAMPLES=200 for a long search).
settings.register_profile("deterministic", derandomize=True)
settings.register_profile("explore", derandomize=False)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "deterministic"))

SYNTH_SCENES = 3
SYNTH_FRAMES = 14
SYNTH_SEED = 0


@dataclass(frozen=True)
class SyntheticData:
    data_root: Path  # holds gts/<scene>/<token>/labels.npz
    infos_path: Path  # nuscenes_infos_val_temporal_v3_scene.pkl
    num_scenes: int
    num_frames: int
    seed: int


@pytest.fixture(scope="session")
def synthetic_data(tmp_path_factory: pytest.TempPathFactory) -> SyntheticData:
    from occplan.data.synthetic import generate_dataset

    root = tmp_path_factory.mktemp("synthetic_val")
    infos = generate_dataset(root, SYNTH_SCENES, SYNTH_FRAMES, seed=SYNTH_SEED, split="val")
    return SyntheticData(root, infos, SYNTH_SCENES, SYNTH_FRAMES, SYNTH_SEED)


@pytest.fixture(autouse=True, scope="session")
def _one_torch_thread():
    """Every test runs torch with one intra-op thread: the tests' tensors are tiny, and on
    a loaded 2-core machine torch's spinning worker threads made a small convolution 30x
    slower than one thread (measured: 68 ms vs 2.3 ms)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
