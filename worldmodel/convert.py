"""Import the public OccWorld checkpoint (wzzheng/OccWorld state_dict) into occplan's model.

Every reference key is renamed by the ordered rules in :data:`KEY_RULES`; the
result must cover the occplan model exactly (no unmatched reference key, no
missing model key, every shape equal), else a :class:`CheckpointError` lists
what is wrong and nothing is written. The reference file is read with
``torch.load(weights_only=True)``: it cannot execute code.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import torch

from occplan.errors import CheckpointError
from worldmodel.checkpoint import MAX_LISTED_KEYS, save_checkpoint
from worldmodel.config import OccWorldConfig
from worldmodel.model import build_occworld

_TEMPORAL = {"0": "attn", "1": "norm1", "2": "ffn", "3": "norm2"}
_EGO = {"0": "temporal", "1": "norm1", "2": "cross", "3": "norm2", "4": "ffn", "5": "norm3"}
_STAGE = {"en": "down_stages", "de": "up_stages"}
_MID = {"block_1": "block1", "attn_1": "attn", "block_2": "block2"}
_TE, _TD = "tokenizer.encoder.levels", "tokenizer.decoder.levels"

# (pattern, replacement) applied in order to the whole key; the first match wins.
KEY_RULES: list[tuple[str, object]] = [
    # --- tokenizer (VAE) ---
    (r"^vae\.class_embeds\.weight$", "tokenizer.class_embed.weight"),
    (r"^vae\.vqvae\.embedding\.weight$", "tokenizer.quantizer.codebook.weight"),
    (r"^vae\.vqvae\.(quant_conv|post_quant_conv)\.(weight|bias)$", r"tokenizer.\1.\2"),
    (r"^vae\.encoder\.down\.(\d+)\.block\.(\d+)\.(.+)$", _TE + r".\1.blocks.\2.\3"),
    (r"^vae\.encoder\.down\.(\d+)\.attn\.(\d+)\.(.+)$", _TE + r".\1.attns.\2.\3"),
    (r"^vae\.encoder\.down\.(\d+)\.downsample\.conv\.(.+)$", _TE + r".\1.resample.\2"),
    (r"^vae\.decoder\.up\.(\d+)\.block\.(\d+)\.(.+)$", _TD + r".\1.blocks.\2.\3"),
    (r"^vae\.decoder\.up\.(\d+)\.attn\.(\d+)\.(.+)$", _TD + r".\1.attns.\2.\3"),
    (r"^vae\.decoder\.up\.(\d+)\.upsample\.conv\.(.+)$", _TD + r".\1.resample.\2"),
    (r"^vae\.(encoder|decoder)\.mid\.(block_1|attn_1|block_2)\.(.+)$",
     lambda m: f"tokenizer.{m[1]}.mid.{_MID[m[2]]}.{m[3]}"),
    (r"^vae\.(encoder|decoder)\.(conv_in|norm_out|conv_out)\.(.+)$", r"tokenizer.\1.\2.\3"),
    # --- transformer ---
    (r"^transformer\.temporal_embeddings\.weight$", "transformer.time_embed.weight"),
    (r"^transformer\.pose_temporal_embeddings\.weight$", "transformer.ego_time_embed.weight"),
    (r"^transformer\.temporal_attentions_(en|de)\.(\d+)\.(\d+)\.([0-3])\.(.+)$",
     lambda m: f"transformer.{_STAGE[m[1]]}.{m[2]}.temporal.{m[3]}.{_TEMPORAL[m[4]]}.{m[5]}"),
    (r"^transformer\.pose_attn_(en|de)\.(\d+)\.(\d+)\.([0-5])\.(.+)$",
     lambda m: f"transformer.{_STAGE[m[1]]}.{m[2]}.ego.{m[3]}.{_EGO[m[4]]}.{m[5]}"),
    (r"^transformer\.encoders\.(\d+)\.(\d+)\.(.+)$", r"transformer.down_stages.\1.spatial.\2.\3"),
    (r"^transformer\.decoders\.(\d+)\.(\d+)\.(.+)$", r"transformer.up_stages.\1.spatial.\2.\3"),
    (r"^transformer\.downsamples\.(\d+)\.(.+)$", r"transformer.down_stages.\1.down.\2"),
    (r"^transformer\.upsamples\.(\d+)\.(.+)$", r"transformer.up_stages.\1.up.\2"),
    (r"^transformer\.pose_en\.(\d+)\.(.+)$", r"transformer.down_stages.\1.ego_mlp.\2"),
    (r"^transformer\.pose_de\.(\d+)\.(.+)$", r"transformer.up_stages.\1.ego_mlp.\2"),
    (r"^transformer\.pose_up\.(\d+)\.(.+)$", r"transformer.up_stages.\1.ego_up.\2"),
    (r"^transformer\.pose_mid\.(.+)$", r"transformer.ego_mid.\1"),
    (r"^transformer\.mid\.(.+)$", r"transformer.mid.\1"),
    (r"^transformer\.conv_out\.(.+)$", r"transformer.conv_out.\1"),
    (r"^transformer\.pose_out\.(.+)$", r"transformer.ego_out.\1"),
    (r"^pose_encoder\.pose_encoder\.(.+)$", r"transformer.ego_encoder.\1"),
    (r"^pose_decoder\.pose_decoder\.(.+)$", r"transformer.ego_decoder.\1"),
]
_COMPILED = [(re.compile(p), r) for p, r in KEY_RULES]
# leaf renames inside the tokenizer blocks
_LEAF = [(re.compile(r"\.nin_shortcut\."), ".shortcut."), (re.compile(r"\.proj_out\."), ".proj.")]


def map_reference_key(key: str) -> str | None:
    """occplan key for reference state_dict ``key`` (None if no rule matches)."""
    for pattern, repl in _COMPILED:
        m = pattern.match(key)
        if m:
            new = repl(m) if callable(repl) else m.expand(repl)
            for leaf, rep in _LEAF:
                new = leaf.sub(rep, new)
            return new
    return None


@dataclass
class ConversionReport:
    """What the conversion found; ``ok`` only when the mapping is complete and exact."""

    num_reference_keys: int
    num_model_keys: int
    mapped: dict[str, str] = field(default_factory=dict)  # reference key -> occplan key
    unmatched_reference_keys: list[str] = field(default_factory=list)
    missing_model_keys: list[str] = field(default_factory=list)
    shape_mismatches: list[str] = field(default_factory=list)
    out_path: str | None = None

    @property
    def ok(self) -> bool:
        return not (self.unmatched_reference_keys or self.missing_model_keys
                    or self.shape_mismatches)

    def summary(self) -> str:
        parts = [f"{len(self.mapped)}/{self.num_reference_keys} reference keys mapped onto "
                 f"{self.num_model_keys} model keys"]
        for name in ("unmatched_reference_keys", "missing_model_keys", "shape_mismatches"):
            items = getattr(self, name)
            if items:
                parts.append(f"{len(items)} {name.replace('_', ' ')} {items[:MAX_LISTED_KEYS]}")
        return "; ".join(parts)


def extract_state_dict(obj: object, where: str) -> dict[str, torch.Tensor]:
    """The tensor dict of a reference checkpoint: a bare state_dict or {'state_dict': ...};
    a DataParallel ``module.`` prefix is stripped."""
    if isinstance(obj, dict) and isinstance(obj.get("state_dict"), dict):
        obj = obj["state_dict"]
    if not isinstance(obj, dict) or not obj:
        raise CheckpointError(f"{where}: expected a state_dict (or {{'state_dict': ...}}), "
                              f"got {type(obj).__name__}")
    out = {}
    for k, v in obj.items():
        if not isinstance(v, torch.Tensor):
            raise CheckpointError(f"{where}: value of key {k!r} is {type(v).__name__}, "
                                  "not a tensor")
        out[k[len("module."):] if k.startswith("module.") else k] = v
    return out


def convert_state_dict(ref_state: dict[str, torch.Tensor], config: OccWorldConfig
                       ) -> tuple[dict[str, torch.Tensor], ConversionReport]:
    """Rename and check ``ref_state`` against the model of ``config`` (built on meta)."""
    with torch.device("meta"):
        model = build_occworld(config)
    expected = model.state_dict()
    report = ConversionReport(len(ref_state), len(expected))
    out: dict[str, torch.Tensor] = {}
    for key, value in ref_state.items():
        new = map_reference_key(key)
        if new is None or new not in expected:
            report.unmatched_reference_keys.append(key)
            continue
        if tuple(value.shape) != tuple(expected[new].shape):
            report.shape_mismatches.append(
                f"{key} -> {new}: {tuple(value.shape)} vs model {tuple(expected[new].shape)}")
            continue
        if new in out:
            report.unmatched_reference_keys.append(f"{key} (duplicate target {new})")
            continue
        report.mapped[key] = new
        out[new] = value
    report.missing_model_keys = sorted(set(expected) - set(report.mapped.values()))
    return out, report


def convert_reference_checkpoint(ref_path: str | os.PathLike, out_path: str | os.PathLike,
                                 config: OccWorldConfig | None = None) -> ConversionReport:
    """Convert a reference OccWorld ``.pth`` into an occplan checkpoint at ``out_path``.

    ``config`` defaults to the published configuration. Raises CheckpointError (and writes
    nothing) unless every key maps, every model key is covered and all shapes agree.
    """
    ref_path = Path(ref_path)
    config = config or OccWorldConfig()
    if not ref_path.is_file():
        raise CheckpointError(f"{ref_path}: reference checkpoint not found")
    try:
        obj = torch.load(ref_path, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - any unpickling failure is a bad checkpoint
        raise CheckpointError(f"{ref_path}: cannot be read safely (weights_only=True): "
                              f"{str(err).splitlines()[0]}") from None
    state, report = convert_state_dict(extract_state_dict(obj, str(ref_path)), config)
    if not report.ok:
        raise CheckpointError(f"{ref_path}: incomplete or mismatched checkpoint, refusing to "
                              f"convert: {report.summary()}")
    model = build_occworld(config)
    model.load_state_dict({k: v.to(torch.float32) for k, v in state.items()}, strict=True)
    save_checkpoint(out_path, model, config,
                    extra={"source": "wzzheng/OccWorld reference checkpoint",
                           "reference_file": ref_path.name,
                           "num_reference_keys": report.num_reference_keys})
    report.out_path = str(out_path)
    return report
