"""World-model checkpoints and the reference-checkpoint converter."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file

from occplan.errors import CheckpointError
from worldmodel import (
    OccWorldConfig,
    TokenizerConfig,
    TransformerConfig,
    build_occworld,
    load_checkpoint,
    save_checkpoint,
)
from worldmodel.convert import convert_reference_checkpoint, convert_state_dict, map_reference_key

ROOT = Path(__file__).resolve().parents[1]
# copy of shared/reference/occworld_state_dict.tsv: every key / shape of the reference model
MANIFEST = ROOT / "tests/data/occworld_state_dict.tsv"


def small_config() -> OccWorldConfig:
    tok = TokenizerConfig(grid_shape=(16, 16, 4), class_dim=4, base_channels=8,
                          latent_dim=16, codebook_size=32)
    tr = TransformerConfig(channels=(16, 32, 64), num_heads=2, temporal_layers=2, ego_layers=1,
                           ego_dim=16)
    return OccWorldConfig(tokenizer=tok, transformer=tr)


def manifest_rows() -> list[tuple[str, tuple[int, ...]]]:
    lines = MANIFEST.read_text().splitlines()[1:]
    return [(k, tuple(ast.literal_eval(s))) for k, s, _ in (ln.split("\t") for ln in lines)]


def test_checkpoint_round_trip(tmp_path):
    torch.manual_seed(0)
    cfg = small_config()
    model = build_occworld(cfg)
    path = save_checkpoint(tmp_path / "wm.safetensors", model, cfg, {"step": 7, "note": "x"})
    loaded, cfg2, extra = load_checkpoint(path)
    assert cfg2 == cfg and extra == {"step": 7, "note": "x"}
    a, b = model.state_dict(), loaded.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert not loaded.training


def test_checkpoint_errors(tmp_path):
    cfg = small_config()
    model = build_occworld(cfg)
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "missing.safetensors")
    (tmp_path / "junk.safetensors").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="not a safetensors"):
        load_checkpoint(tmp_path / "junk.safetensors")
    path = save_checkpoint(tmp_path / "ok.safetensors", model, cfg)
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata()
        state = {k: f.get_tensor(k) for k in f.keys()}
    dropped = dict(state)
    dropped.pop("tokenizer.class_embed.weight")
    dropped["extra.weight"] = torch.zeros(1)
    save_file(dropped, str(tmp_path / "keys.safetensors"), metadata=meta)
    with pytest.raises(CheckpointError, match="missing key.*class_embed.*unexpected.*extra"):
        load_checkpoint(tmp_path / "keys.safetensors")
    bad = dict(state)
    bad["transformer.conv_out.bias"] = torch.zeros(5)
    save_file(bad, str(tmp_path / "shape.safetensors"), metadata=meta)
    with pytest.raises(CheckpointError, match="shape mismatch.*conv_out.bias"):
        load_checkpoint(tmp_path / "shape.safetensors")
    save_file(state, str(tmp_path / "fmt.safetensors"), metadata={"format": "other"})
    with pytest.raises(CheckpointError, match="format"):
        load_checkpoint(tmp_path / "fmt.safetensors")


def test_manifest_maps_completely_onto_paper_model():
    ref = {k: torch.empty(shape, device="meta") for k, shape in manifest_rows()}
    assert len(ref) == 768
    state, report = convert_state_dict(ref, OccWorldConfig())
    assert report.ok, report.summary()
    assert len(report.mapped) == 768 and len(set(report.mapped.values())) == 768
    assert sum(v.numel() for v in state.values()) == 72_385_578


def _reference_state_for(model) -> dict[str, torch.Tensor]:
    """A reference-named state_dict holding ``model``'s values: the paper's keys whose
    target exists in the small model (same architecture, so the same key set)."""
    ours = model.state_dict()
    ref = {}
    for k, _ in manifest_rows():
        new = map_reference_key(k)
        if new in ours:
            ref[k] = ours[new].clone()
    assert len(ref) == len(ours), "small config must use a subset of the paper's keys"
    return ref


def test_convert_reference_checkpoint_file(tmp_path):
    torch.manual_seed(0)
    cfg = small_config()
    model = build_occworld(cfg)
    ref = _reference_state_for(model)
    torch.save({"state_dict": {"module." + k: v for k, v in ref.items()}, "epoch": 3},
               tmp_path / "ref.pth")
    report = convert_reference_checkpoint(tmp_path / "ref.pth", tmp_path / "out.safetensors", cfg)
    assert report.ok and report.out_path
    loaded, _, extra = load_checkpoint(tmp_path / "out.safetensors")
    assert extra["num_reference_keys"] == len(ref)
    a, b = model.state_dict(), loaded.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)

    incomplete = dict(ref)
    incomplete.pop("vae.vqvae.embedding.weight")
    incomplete["vae.unknown.weight"] = torch.zeros(2)
    torch.save(incomplete, tmp_path / "bad.pth")
    with pytest.raises(CheckpointError, match="refusing.*unmatched.*unknown.*missing.*codebook"):
        convert_reference_checkpoint(tmp_path / "bad.pth", tmp_path / "bad.safetensors", cfg)
    assert not (tmp_path / "bad.safetensors").exists()
    with pytest.raises(CheckpointError, match="not found"):
        convert_reference_checkpoint(tmp_path / "nope.pth", tmp_path / "x.safetensors", cfg)


def test_convert_refuses_code_in_pickle(tmp_path):
    class Evil:
        def __reduce__(self):
            return (print, ("executed",))

    torch.save({"state_dict": {"a": Evil()}}, tmp_path / "evil.pth")
    with pytest.raises(CheckpointError, match="weights_only"):
        convert_reference_checkpoint(tmp_path / "evil.pth", tmp_path / "o.safetensors")


def test_cli_convert_checkpoint(tmp_path, capsys):
    from occplan.cli import main

    assert main(["convert-checkpoint", str(tmp_path / "none.pth"), str(tmp_path / "o")]) == 2
    assert "not found" in capsys.readouterr().err


def test_shipped_checkpoint_is_tiny_yaml_and_can_predict_every_class():
    from worldmodel import load_occworld_config
    from worldmodel.checkpoint import resolve_checkpoint

    model, config, extra = load_checkpoint(resolve_checkpoint("occworld-tiny-synth"))
    assert config == load_occworld_config(ROOT / "configs/worldmodel/tiny.yaml")
    # a class whose embedding row lies inside the others' hull is never decoded
    assert model.tokenizer.unreachable_classes() == []
    assert extra["tokenizer_stage"]["unreachable_classes"] == []
