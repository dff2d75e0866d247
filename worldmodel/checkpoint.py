"""occplan world-model checkpoints: one safetensors file (weights) whose header metadata
holds the model config and caller metadata as JSON. Loading never executes code."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file

import occplan
from occplan.atomic import atomic_path
from occplan.errors import CheckpointError, ConfigError
from worldmodel.config import OccWorldConfig, config_from_dict, config_to_dict
from worldmodel.model import OccWorld, build_occworld

CHECKPOINT_FORMAT = "occplan.worldmodel"
CHECKPOINT_VERSION = "1"
MAX_LISTED_KEYS = 8  # keys named in an error message
CHECKPOINT_DIR = Path(occplan.__file__).parent / "checkpoints"
"""The shipped checkpoints (package data of ``occplan``), found by name."""
CHECKPOINT_SUFFIXES = (".safetensors", ".pt", ".pth")


def save_checkpoint(path: str | os.PathLike, model: OccWorld, config: OccWorldConfig,
                    extra: dict[str, Any] | None = None) -> Path:
    """Write ``model``'s weights, ``config`` and JSON-serialisable ``extra`` atomically."""
    path = Path(path)
    if not isinstance(config, OccWorldConfig):
        raise CheckpointError(f"{path}: config must be an OccWorldConfig, "
                              f"got {type(config).__name__}")
    try:
        extra_json = json.dumps(extra or {})
    except (TypeError, ValueError) as err:
        raise CheckpointError(f"{path}: extra metadata is not JSON-serialisable: {err}") from None
    tensors = {k: v.detach().to("cpu").contiguous() for k, v in model.state_dict().items()}
    metadata = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "config": json.dumps(config_to_dict(config)),
        "extra": extra_json,
    }
    with atomic_path(path) as tmp:
        save_file(tensors, str(tmp), metadata=metadata)
    return path


def read_checkpoint(path: str | os.PathLike) -> tuple[dict[str, torch.Tensor], OccWorldConfig,
                                                      dict[str, Any]]:
    """(state_dict on CPU, config, extra) from a checkpoint file, with CheckpointErrors."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint file not found")
    try:
        with safe_open(str(path), framework="pt", device="cpu") as f:
            meta = f.metadata() or {}
            state = {k: f.get_tensor(k) for k in f.keys()}
    except (SafetensorError, OSError, ValueError) as err:
        raise CheckpointError(f"{path}: not a safetensors checkpoint ({err})") from None
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: metadata 'format' is {meta.get('format')!r}, expected "
                              f"{CHECKPOINT_FORMAT!r} (convert reference .pth files with "
                              "`occplan convert-checkpoint`)")
    if meta.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError(f"{path}: unsupported checkpoint version {meta.get('version')!r}")
    try:
        config = config_from_dict(json.loads(meta["config"]))
        extra = json.loads(meta.get("extra", "{}"))
    except (KeyError, json.JSONDecodeError, ConfigError) as err:
        raise CheckpointError(f"{path}: invalid config metadata: {err}") from None
    return state, config, extra


def check_state_dict(state: dict[str, torch.Tensor], model: torch.nn.Module,
                     where: str) -> None:
    """Raise CheckpointError naming missing / unexpected keys and shape mismatches."""
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    problems = []
    if missing:
        problems.append(f"{len(missing)} missing key(s) {missing[:MAX_LISTED_KEYS]}")
    if unexpected:
        problems.append(f"{len(unexpected)} unexpected key(s) {unexpected[:MAX_LISTED_KEYS]}")
    bad = [f"{k}: {tuple(state[k].shape)} vs model {tuple(v.shape)}"
           for k, v in expected.items() if k in state and state[k].shape != v.shape]
    if bad:
        problems.append(f"{len(bad)} shape mismatch(es) {bad[:MAX_LISTED_KEYS]}")
    nonfinite = [k for k, v in state.items()
                 if v.is_floating_point() and not bool(torch.isfinite(v).all())]
    if nonfinite:
        problems.append(f"{len(nonfinite)} tensor(s) with NaN / inf values "
                        f"{nonfinite[:MAX_LISTED_KEYS]}")
    if problems:
        raise CheckpointError(f"{where}: " + "; ".join(problems))


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu"
                    ) -> tuple[OccWorld, OccWorldConfig, dict[str, Any]]:
    """Rebuild the model from a checkpoint: (model in eval mode on ``map_location``,
    config, extra)."""
    state, config, extra = read_checkpoint(path)
    model = build_occworld(config)
    check_state_dict(state, model, str(path))
    model.load_state_dict(state, strict=True)
    return model.to(map_location).eval(), config, extra


def resolve_checkpoint(name_or_path: str | Path) -> Path:
    """A shipped checkpoint name (``occplan/checkpoints/<name>.*``) or a path -> existing path."""
    path = Path(name_or_path)
    if path.is_file():
        return path
    for suffix in ("", *CHECKPOINT_SUFFIXES):
        candidate = CHECKPOINT_DIR / f"{name_or_path}{suffix}"
        if candidate.is_file():
            return candidate
    shipped = sorted(p.stem for p in CHECKPOINT_DIR.glob("*") if p.suffix in CHECKPOINT_SUFFIXES)
    raise CheckpointError(f"checkpoint {str(name_or_path)!r} not found (not a file, and not a "
                          f"shipped name; shipped: {shipped or 'none'})")  # fmt: skip
