"""Scene tokenizer: a VQ-VAE over BEV-folded 3-D occupancy (OccWorld, Sec. 3.2).

occ (B, X, Y, Z) class ids -> class embedding (B, X, Y, Z, E) -> BEV
(B, Z*E, X, Y) -> 2-D ResNet encoder -> latent (B, D, H, W) -> nearest code
(B, H, W) -> decoder -> (B, Z*E, X, Y) -> dot product with the class-embedding
table -> class logits (B, C, X, Y, Z).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from einops import rearrange
from scipy.optimize import linprog
from torch import Tensor, nn

from occplan.constants import FREE
from occplan.errors import DataError
from worldmodel.config import TokenizerConfig


def unreachable_rows(table, tol: float = 1e-7) -> list[int]:
    """Rows c of ``table`` (C, D) that maximise no linear function strictly.

    One linear program per row: maximise t subject to <h, e_j - e_c> + t <= 0 for all
    j != c, with h in [-1, 1]^D and t <= 1; row c is reachable iff the optimum t > tol.
    """
    table = np.asarray(table, dtype=np.float64)
    if table.ndim != 2 or not np.isfinite(table).all():
        raise ValueError(f"unreachable_rows: expected a finite (C, D) table, got shape "
                         f"{table.shape}")
    rows, dim = table.shape
    unreachable = []
    for c in range(rows):
        others = np.delete(table, c, axis=0) - table[c]
        if others.shape[0] == 0:
            continue
        a_ub = np.hstack([others, np.ones((others.shape[0], 1))])
        res = linprog(np.r_[np.zeros(dim), -1.0], A_ub=a_ub, b_ub=np.zeros(others.shape[0]),
                      bounds=[(-1.0, 1.0)] * dim + [(None, 1.0)], method="highs")
        if res.status != 0 or -res.fun <= tol:
            unreachable.append(c)
    return unreachable


def group_norm(channels: int, config: TokenizerConfig) -> nn.GroupNorm:
    """GroupNorm as in the reference: channels // 4 groups up to 32 channels, else norm_groups."""
    groups = channels // 4 if channels <= 32 else config.norm_groups
    return nn.GroupNorm(groups, channels, eps=config.norm_eps, affine=True)


class ResBlock(nn.Module):
    """GroupNorm-swish-conv3x3 twice, with a 1x1 shortcut when the width changes."""

    def __init__(self, c_in: int, c_out: int, config: TokenizerConfig):
        super().__init__()
        self.norm1 = group_norm(c_in, config)
        self.conv1 = nn.Conv2d(c_in, c_out, 3, 1, 1)
        self.norm2 = group_norm(c_out, config)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1)
        self.shortcut = nn.Conv2d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: Tensor) -> Tensor:  # (N, C_in, H, W) -> (N, C_out, H, W)
        h = self.conv1(F.silu(self.norm1(x)))
        h = self.conv2(F.silu(self.norm2(h)))
        return self.shortcut(x) + h


class SelfAttention2d(nn.Module):
    """Single-head self-attention over all H*W positions (1x1-conv projections)."""

    def __init__(self, channels: int, config: TokenizerConfig):
        super().__init__()
        self.norm = group_norm(channels, config)
        self.q = nn.Conv2d(channels, channels, 1)
        self.k = nn.Conv2d(channels, channels, 1)
        self.v = nn.Conv2d(channels, channels, 1)
        self.proj = nn.Conv2d(channels, channels, 1)

    def forward(self, x: Tensor) -> Tensor:  # (N, C, H, W)
        n, c, h, w = x.shape
        y = self.norm(x)
        # contiguous: a permuted view sends batch-1 attention to SDPA's slower math kernel
        q, k, v = (rearrange(f(y), "n c h w -> n 1 (h w) c").contiguous()
                   for f in (self.q, self.k, self.v))
        out = F.scaled_dot_product_attention(q, k, v)  # (N, 1, HW, C)
        out = rearrange(out, "n 1 (h w) c -> n c h w", h=h, w=w)
        return x + self.proj(out)


class Level(nn.Module):
    """One resolution level: residual blocks, optional attention after each, optional resample."""

    def __init__(self, c_in: int, c_out: int, attn: bool, config: TokenizerConfig):
        super().__init__()
        widths = [c_in] + [c_out] * config.num_res_blocks
        self.blocks = nn.ModuleList(
            ResBlock(a, b, config) for a, b in zip(widths[:-1], widths[1:], strict=True))
        self.attns = nn.ModuleList(
            SelfAttention2d(c_out, config) for _ in range(config.num_res_blocks) if attn)
        self.resample: nn.Module | None = None

    def run_blocks(self, x: Tensor) -> Tensor:
        for i, block in enumerate(self.blocks):
            x = block(x)
            if len(self.attns):
                x = self.attns[i](x)
        return x


class MidBlock(nn.Module):
    """ResBlock, self-attention, ResBlock at the latent resolution."""

    def __init__(self, channels: int, config: TokenizerConfig):
        super().__init__()
        self.block1 = ResBlock(channels, channels, config)
        self.attn = SelfAttention2d(channels, config)
        self.block2 = ResBlock(channels, channels, config)

    def forward(self, x: Tensor) -> Tensor:
        return self.block2(self.attn(self.block1(x)))


class Encoder2d(nn.Module):
    """BEV (N, Z*E, X, Y) -> latent (N, D, H, W); each level but the last halves X, Y."""

    def __init__(self, config: TokenizerConfig):
        super().__init__()
        ch = config.base_channels
        mults = config.channel_mult
        self.conv_in = nn.Conv2d(config.bev_channels, ch, 3, 1, 1)
        self.levels = nn.ModuleList()
        c_in = ch
        for i, mult in enumerate(mults):
            last = i == len(mults) - 1
            level = Level(c_in, ch * mult, attn=last and config.attn_at_latent, config=config)
            if not last:
                level.resample = nn.Conv2d(ch * mult, ch * mult, 3, 2, 1)
            self.levels.append(level)
            c_in = ch * mult
        self.mid = MidBlock(c_in, config)
        self.norm_out = group_norm(c_in, config)
        self.conv_out = nn.Conv2d(c_in, config.latent_dim, 3, 1, 1)

    def forward(self, x: Tensor) -> Tensor:
        h = self.conv_in(x)
        for level in self.levels:
            h = level.run_blocks(h)
            if level.resample is not None:
                h = level.resample(h)
        h = self.mid(h)
        return self.conv_out(F.silu(self.norm_out(h)))


class Decoder2d(nn.Module):
    """Latent (N, D, H, W) -> BEV features (N, Z*E, X, Y), mirroring :class:`Encoder2d`.

    ``levels[i]`` holds the level of resolution i (0 = full), run from the last to the
    first; each level but level 0 ends with nearest x2 upsampling, padding to the
    encoder's size at that level and a 3x3 conv.
    """

    def __init__(self, config: TokenizerConfig):
        super().__init__()
        ch = config.base_channels
        mults = config.channel_mult
        c = ch * mults[-1]
        self.conv_in = nn.Conv2d(config.latent_dim, c, 3, 1, 1)
        self.mid = MidBlock(c, config)
        levels: list[Level] = []
        for i in reversed(range(len(mults))):
            last = i == len(mults) - 1
            level = Level(c, ch * mults[i], attn=last and config.attn_at_latent, config=config)
            if i != 0:
                level.resample = nn.Conv2d(ch * mults[i], ch * mults[i], 3, 1, 1)
            levels.insert(0, level)
            c = ch * mults[i]
        self.levels = nn.ModuleList(levels)
        self.norm_out = group_norm(c, config)
        self.conv_out = nn.Conv2d(c, config.bev_channels, 3, 1, 1)
        # (H, W) at each level i = 0 .. L-1 (level 0 = input grid), for the upsample padding
        sizes = [tuple(config.grid_shape[:2])]
        for _ in range(len(mults) - 1):
            sizes.append(((sizes[-1][0] + 1) // 2, (sizes[-1][1] + 1) // 2))
        self.level_sizes: list[tuple[int, int]] = sizes

    def trunk(self, z: Tensor) -> Tensor:
        """Latent (N, D, H, W) -> the input of ``conv_out`` (N, base_channels, X, Y).

        Every GroupNorm up to here normalises over the whole plane, so no part of this
        output can be computed from a crop of its input; ``conv_out`` (a 3x3 conv) and the
        class dot product after it are the only local steps."""
        h = self.mid(self.conv_in(z))
        for i in reversed(range(len(self.levels))):
            level = self.levels[i]
            h = level.run_blocks(h)
            if level.resample is not None:
                h = F.interpolate(h, scale_factor=2.0, mode="nearest")
                h = pad_to(h, self.level_sizes[i - 1])
                h = level.resample(h)
        return F.silu(self.norm_out(h))

    def forward(self, z: Tensor) -> Tensor:
        return self.conv_out(self.trunk(z))


def pad_to(x: Tensor, size: tuple[int, int]) -> Tensor:
    """Zero-pad (N, C, H, W) to ``size`` (H', W') >= (H, W), centre split (extra cell last)."""
    dh, dw = size[0] - x.shape[-2], size[1] - x.shape[-1]
    if dh == 0 and dw == 0:
        return x
    return F.pad(x, [dw // 2, dw - dw // 2, dh // 2, dh - dh // 2])


@dataclass
class QuantizerOutput:
    codes: Tensor  # (B, D, H, W) straight-through quantized latent
    indices: Tensor  # (B, H, W) long code index
    loss: Tensor  # () codebook + beta * commitment
    perplexity: Tensor  # () exp(entropy) of the code histogram of this batch
    usage: Tensor  # () fraction of the codebook used in this batch


class VectorQuantizer(nn.Module):
    """Nearest code by L2 distance, straight-through gradient, codebook + commitment loss."""

    def __init__(self, codebook_size: int, dim: int, beta: float):
        super().__init__()
        self.codebook = nn.Embedding(codebook_size, dim)
        nn.init.uniform_(self.codebook.weight, -1.0 / codebook_size, 1.0 / codebook_size)
        self.beta = beta

    def nearest(self, z: Tensor) -> Tensor:
        """(B, D, H, W) latent -> (B, H, W) index of the nearest code (squared L2)."""
        b, d, h, w = z.shape
        flat = rearrange(z, "b d h w -> (b h w) d")
        e = self.codebook.weight  # (K, D)
        dist = (flat**2).sum(1, keepdim=True) + (e**2).sum(1) - 2.0 * flat @ e.t()
        return dist.argmin(1).view(b, h, w)

    def lookup(self, indices: Tensor) -> Tensor:
        """(..., H, W) long indices -> (..., D, H, W) code vectors."""
        return torch.movedim(self.codebook(indices), -1, -3)

    def forward(self, z: Tensor) -> QuantizerOutput:
        indices = self.nearest(z)
        zq = self.lookup(indices)
        # reference "legacy" form: beta weighs the codebook term
        loss = F.mse_loss(zq.detach(), z) + self.beta * F.mse_loss(zq, z.detach())
        codes = z + (zq - z).detach()
        counts = torch.bincount(indices.flatten(), minlength=self.codebook.num_embeddings)
        probs = counts.float() / indices.numel()
        perplexity = torch.exp(-(probs * torch.log(probs.clamp_min(1e-10))).sum())
        usage = (counts > 0).float().mean()
        return QuantizerOutput(codes, indices, loss, perplexity, usage)


@dataclass
class TokenizerOutput:
    """Result of :meth:`SceneTokenizer.forward` (training the tokenizer)."""

    logits: Tensor  # (B, C, X, Y, Z) class logits
    indices: Tensor  # (B, H, W) long code indices
    vq_loss: Tensor  # () codebook + commitment loss
    perplexity: Tensor  # () codebook perplexity of this batch
    usage: Tensor  # () fraction of codes used in this batch


class SceneTokenizer(nn.Module):
    """VQ-VAE scene tokenizer. Tensor in, tensor out; device comes from the inputs."""

    def __init__(self, config: TokenizerConfig):
        super().__init__()
        self.config = config
        self.class_embed = nn.Embedding(config.num_classes, config.class_dim)
        self.encoder = Encoder2d(config)
        self.quant_conv = nn.Conv2d(config.latent_dim, config.latent_dim, 1)
        self.quantizer = VectorQuantizer(config.codebook_size, config.latent_dim, config.beta)
        self.post_quant_conv = nn.Conv2d(config.latent_dim, config.latent_dim, 1)
        self.decoder = Decoder2d(config)

    # --- validation ---------------------------------------------------------------------
    def check_occupancy(self, occ: Tensor, name: str = "occ") -> None:
        """Raise DataError unless ``occ`` is (..., X, Y, Z) integer class ids in [0, C)."""
        grid = tuple(self.config.grid_shape)
        if not isinstance(occ, Tensor):
            raise DataError(f"{name}: expected a torch.Tensor, got {type(occ).__name__}")
        if occ.dim() < 3 or tuple(occ.shape[-3:]) != grid:
            raise DataError(f"{name}: expected shape (..., {grid[0]}, {grid[1]}, {grid[2]}) "
                            f"(X, Y, Z), got {tuple(occ.shape)}")
        if occ.dtype.is_floating_point or occ.dtype == torch.bool or occ.is_complex():
            raise DataError(f"{name}: expected integer class ids, got dtype {occ.dtype}")
        if occ.numel() and (int(occ.min()) < 0 or int(occ.max()) >= self.config.num_classes):
            raise DataError(f"{name}: class ids must lie in [0, {self.config.num_classes - 1}], "
                            f"got range [{int(occ.min())}, {int(occ.max())}]")

    # --- encode ------------------------------------------------------------------------
    def encode_latent(self, occ: Tensor) -> Tensor:
        """(B, X, Y, Z) class ids -> (B, D, H, W) pre-quantization latent (after quant_conv)."""
        self.check_occupancy(occ)
        if occ.dim() != 4:
            raise DataError(f"occ: expected (B, X, Y, Z), got {tuple(occ.shape)}")
        x = self.class_embed(occ.long())  # (B, X, Y, Z, E)
        x = rearrange(x, "b x y z e -> b (z e) x y")
        return self.quant_conv(self.encoder(x))

    def encode(self, occ: Tensor) -> tuple[Tensor, Tensor]:
        """(B, X, Y, Z) class ids -> (indices (B, H, W) long, codes (B, D, H, W) code vectors)."""
        indices = self.quantizer.nearest(self.encode_latent(occ))
        return indices, self.quantizer.lookup(indices)

    # --- decode (the one decode path) ---------------------------------------------------
    def decode_features(self, codes_or_indices: Tensor,
                        layers: tuple[int, int] | None = None) -> Tensor:
        """Codes (B, D, H, W) float or indices (B, H, W) long -> decoded BEV features
        (B, Z*E, X, Y), the input of :meth:`class_logits`; with ``layers`` = (lo, hi) only
        those of height layers lo .. hi-1, (B, (hi-lo)*E, X, Y): the same values (each
        output channel of the last conv is computed on its own), less work."""
        x = self._post_quant(codes_or_indices)
        if layers is None:
            return self.decoder(x)
        lo, hi = self._check_layers(layers)
        e = self.config.class_dim
        conv = self.decoder.conv_out
        return F.conv2d(self.decoder.trunk(x), conv.weight[lo * e:hi * e],
                        conv.bias[lo * e:hi * e], conv.stride, conv.padding)

    def _check_layers(self, layers) -> tuple[int, int]:
        nz = self.config.grid_shape[2]
        lo, hi = (int(v) for v in layers)
        if not 0 <= lo < hi <= nz:
            raise DataError(f"layers: expected (lo, hi) with 0 <= lo < hi <= {nz}, "
                            f"got {tuple(layers)}")
        return lo, hi

    def _post_quant(self, codes_or_indices: Tensor) -> Tensor:
        """Codes or indices -> the decoder's input (B, D, H, W) (validated)."""
        x = codes_or_indices
        if not x.dtype.is_floating_point:
            if x.dim() != 3:
                raise DataError(f"indices: expected (B, H, W), got {tuple(x.shape)}")
            if x.numel() and (int(x.min()) < 0 or int(x.max()) >= self.config.codebook_size):
                raise DataError(f"indices: must lie in [0, {self.config.codebook_size - 1}]")
            x = self.quantizer.lookup(x.long())
        if x.dim() != 4 or x.shape[1] != self.config.latent_dim:
            raise DataError(f"codes: expected (B, {self.config.latent_dim}, H, W), "
                            f"got {tuple(x.shape)}")
        return self.post_quant_conv(x)

    def class_logits(self, features: Tensor) -> Tensor:
        """Decoded features (B, Z*E, X', Y) (any X' rows) -> class logits (B, X', Y, Z, C):
        each voxel's (E,) feature dotted with the class-embedding table."""
        h = rearrange(features, "b (z e) x y -> b x y z e", e=self.config.class_dim)
        return h @ self.class_embed.weight.t()

    def decode(self, codes_or_indices: Tensor) -> Tensor:
        """Codes (B, D, H, W) float or indices (B, H, W) long -> class logits (B, C, X, Y, Z)."""
        logits = self.class_logits(self.decode_features(codes_or_indices))  # (B, X, Y, Z, C)
        return logits.permute(0, 4, 1, 2, 3)  # (B, C, X, Y, Z)

    def decode_classes(self, codes_or_indices: Tensor, rows: int = 8,
                       layers: tuple[int, int] | None = None) -> Tensor:
        """Codes or indices as :meth:`decode` -> class ids (B, X, Y, Z) uint8, the argmax of
        :meth:`decode`'s logits, without holding them: the logits of ``rows`` grid rows (X)
        at a time are formed and reduced (the full float logits of a 200 x 200 x 16 frame
        are 11.5 MB, ``rows=8`` of them 0.5 MB, which stays in cache).

        ``layers`` = (lo, hi): decode height layers lo .. hi-1 only (the same ids there)
        and fill the others with FREE, for a caller that reads only a height band (the
        planner's cost maps: the planning decode, ``worldmodel.forecast.DecodeView``)."""
        lo, hi = (0, self.config.grid_shape[2]) if layers is None else self._check_layers(layers)
        features = self.decode_features(codes_or_indices, layers)  # (B, (hi-lo)*E, X, Y)
        b, _, nx, ny = features.shape
        out = torch.empty(b, nx, ny, self.config.grid_shape[2], dtype=torch.uint8,
                          device=features.device)
        if layers is not None:
            out.fill_(FREE)
        for x0 in range(0, nx, rows):
            logits = self.class_logits(features[:, :, x0:x0 + rows])  # (B, rows, Y, hi-lo, C)
            out[:, x0:x0 + rows, :, lo:hi] = logits.argmax(-1).to(torch.uint8)
        return out

    def unreachable_classes(self) -> list[int]:
        """Class ids that :meth:`decode` can never predict, whatever the decoder outputs.

        The logits are dot products with the class-embedding rows (tied, no bias), so class
        c can win the argmax somewhere iff some direction h has <h, e_c> > <h, e_j> for
        every j != c, i.e. e_c is a vertex of the embeddings' convex hull. A class whose
        row lies inside the hull (a risk when class_dim is small: with class_dim 4 the
        first tiny checkpoints lost truck, trailer, construction vehicle and bicycle this
        way) scores 0 IoU however long the tokenizer trains.
        """
        return unreachable_rows(self.class_embed.weight.detach().double().cpu().numpy())

    def forward(self, occ: Tensor) -> TokenizerOutput:
        """Reconstruct ``occ`` (B, X, Y, Z) through the quantized latent (training step)."""
        q = self.quantizer(self.encode_latent(occ))
        logits = self.decode(q.codes)
        return TokenizerOutput(logits, q.indices, q.loss, q.perplexity, q.usage)
