"""Cache of the frozen tokenizer's code indices for every frame of a split (stage 2 input).

Stage 2 trains the transformer on code indices only, so each frame is encoded
once by the frozen tokenizer and the indices are stored in one file.

File format (``safetensors``, written atomically)::

    tensors   "indices": int16 (N, H, W)   code index of every latent cell of frame n
    metadata  "format": "occplan-token-cache", "version": "1",
              "frame_keys": JSON list of N "scene/token" strings (row n = frame n),
              "tokenizer_sha256": hash of the tokenizer's config and weights,
              "data_sha256": hash of the info pickle and of every labels.npz (bytes),
              "codebook_size", "latent_shape": JSON

The cache is reused only when both hashes and the frame keys match the current
tokenizer and data; otherwise it is rebuilt (and the file replaced). With
several processes every rank encodes its share of the frames, rank 0 gathers
and writes the file, and every rank then reads it.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.distributed as dist
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import nn
from torch.utils.data import DataLoader, Dataset

from occplan.atomic import atomic_path
from occplan.errors import CheckpointError, DataError
from occplan.fingerprint import sha256_file
from worldmodel.train.distributed import DistContext

CACHE_FORMAT = "occplan-token-cache"
CACHE_VERSION = "1"


def data_fingerprint(infos_path: str | os.PathLike, label_paths: list[Path],
                     keys: list[str]) -> str:
    """SHA-256 over the info pickle and every labels file (bytes), in frame order."""
    h = hashlib.sha256()
    sha256_file(infos_path, h)
    for key, path in zip(keys, label_paths, strict=True):
        h.update(key.encode())
        h.update(bytes.fromhex(sha256_file(path)))
    return h.hexdigest()


def tokenizer_fingerprint(tokenizer: nn.Module) -> str:
    """SHA-256 over the tokenizer's config and every tensor of its state_dict."""
    h = hashlib.sha256(repr(getattr(tokenizer, "config", None)).encode())
    for name, tensor in sorted(tokenizer.state_dict().items()):
        h.update(name.encode())
        h.update(str(tuple(tensor.shape)).encode())
        h.update(tensor.detach().cpu().contiguous().view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


@dataclass(frozen=True)
class TokenCache:
    """Code indices of every frame of a split, addressable by frame key."""

    keys: tuple[str, ...]  # "scene/token" of row n
    indices: torch.Tensor  # (N, H, W) int16 code indices
    tokenizer_sha256: str
    data_sha256: str

    def __post_init__(self) -> None:
        if self.indices.dim() != 3 or self.indices.shape[0] != len(self.keys):
            raise DataError(f"TokenCache: indices {tuple(self.indices.shape)} do not match "
                            f"{len(self.keys)} frame keys")
        object.__setattr__(self, "_row", {k: i for i, k in enumerate(self.keys)})

    def rows(self, keys: list[str] | tuple[str, ...]) -> torch.Tensor:
        """(len(keys), H, W) int64 indices of the given frames."""
        try:
            rows = [self._row[k] for k in keys]  # type: ignore[attr-defined]
        except KeyError as err:
            raise DataError(f"TokenCache: frame {err} is not in the cache") from None
        return self.indices[rows].long()

    def save(self, path: str | os.PathLike, codebook_size: int) -> None:
        meta = {
            "format": CACHE_FORMAT, "version": CACHE_VERSION,
            "frame_keys": json.dumps(list(self.keys)),
            "tokenizer_sha256": self.tokenizer_sha256, "data_sha256": self.data_sha256,
            "codebook_size": str(codebook_size),
            "latent_shape": json.dumps(list(self.indices.shape[1:])),
        }
        with atomic_path(path) as tmp:
            save_file({"indices": self.indices.contiguous()}, str(tmp), metadata=meta)


def read_token_cache(path: str | os.PathLike) -> TokenCache:
    """Read a cache file; CheckpointError when it is not one."""
    path = Path(path)
    try:
        from safetensors import safe_open

        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
        tensors = load_file(str(path))
    except (OSError, SafetensorError) as err:
        raise CheckpointError(f"{path}: not a readable token cache ({err})") from None
    if meta.get("format") != CACHE_FORMAT or "indices" not in tensors:
        raise CheckpointError(f"{path}: not an occplan token cache")
    return TokenCache(tuple(json.loads(meta["frame_keys"])), tensors["indices"],
                      meta["tokenizer_sha256"], meta["data_sha256"])


@torch.no_grad()
def encode_frames(tokenizer: nn.Module, frames: Dataset, ctx: DistContext,
                  batch_size: int = 4) -> torch.Tensor:
    """Code indices (N, H, W) int16 of every frame (items (X, Y, Z) int64), all ranks sharing."""
    was_training = tokenizer.training
    tokenizer.eval()
    mine = list(range(ctx.rank, len(frames), ctx.world_size))
    loader = DataLoader(torch.utils.data.Subset(frames, mine), batch_size=batch_size)
    parts = [tokenizer.encode(occ.to(ctx.device))[0].to(torch.int16).cpu() for occ in loader]
    tokenizer.train(was_training)
    local = torch.cat(parts) if parts else torch.zeros(0, dtype=torch.int16)
    if not ctx.distributed:
        return local
    gathered: list[torch.Tensor | None] = [None] * ctx.world_size
    dist.all_gather_object(gathered, local)
    out = torch.empty((len(frames), *gathered[0].shape[1:]), dtype=torch.int16)
    for rank, chunk in enumerate(gathered):
        out[rank::ctx.world_size] = chunk
    return out


def load_or_build_token_cache(
    path: str | os.PathLike,
    tokenizer: nn.Module,
    frames: Dataset,
    keys: list[str],
    data_sha256: str,
    ctx: DistContext,
    batch_size: int = 4,
) -> tuple[TokenCache, bool]:
    """The cache at ``path`` when it matches (tokenizer, data, keys), else a rebuilt one.

    Args:
        frames: dataset of (X, Y, Z) int64 frames, item n = frame ``keys[n]``.
        data_sha256: :func:`data_fingerprint` of the split.

    Returns:
        (cache, rebuilt): ``rebuilt`` is False when the file on disk was reused.
    """
    path = Path(path)
    tok_sha = tokenizer_fingerprint(tokenizer)
    cached = None
    if path.is_file():
        try:
            cached = read_token_cache(path)
        except CheckpointError:
            cached = None
    reuse = (cached is not None and cached.tokenizer_sha256 == tok_sha
             and cached.data_sha256 == data_sha256 and list(cached.keys) == list(keys))
    if ctx.distributed:  # rank 0 decides for all (the run directory is shared)
        decision = [reuse]
        dist.broadcast_object_list(decision, src=0)
        reuse = bool(decision[0])
    if reuse:
        return (cached if cached is not None else read_token_cache(path)), False
    indices = encode_frames(tokenizer, frames, ctx, batch_size)
    cache = TokenCache(tuple(keys), indices, tok_sha, data_sha256)
    if ctx.is_main:
        cache.save(path, tokenizer.config.codebook_size)
    ctx.barrier()
    return cache, True
