"""OccWorld world model: VQ-VAE scene tokenizer + spatial-temporal transformer with ego token.

Public API::

    from worldmodel import load_occworld_config, build_occworld, Forecaster
    model = build_occworld(load_occworld_config("configs/worldmodel/tiny.yaml"))
    fc = Forecaster(model).forecast(history_occ, history_disp, command)
"""

from worldmodel.checkpoint import load_checkpoint, save_checkpoint
from worldmodel.config import (
    OccWorldConfig,
    TokenizerConfig,
    TransformerConfig,
    load_occworld_config,
)
from worldmodel.forecast import Forecast, Forecaster, SampledForecast, SamplingConfig
from worldmodel.model import OccWorld, build_occworld, count_parameters
from worldmodel.tokenizer import SceneTokenizer, TokenizerOutput
from worldmodel.transformer import DEFAULT_COMMAND, KVCache, WorldTransformer

__all__ = [
    "DEFAULT_COMMAND",
    "Forecast",
    "Forecaster",
    "KVCache",
    "OccWorld",
    "OccWorldConfig",
    "SampledForecast",
    "SamplingConfig",
    "SceneTokenizer",
    "TokenizerConfig",
    "TokenizerOutput",
    "TransformerConfig",
    "WorldTransformer",
    "build_occworld",
    "count_parameters",
    "load_checkpoint",
    "load_occworld_config",
    "save_checkpoint",
]
