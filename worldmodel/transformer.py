"""Spatial-temporal generative transformer with the ego token (OccWorld, Sec. 3.3).

Every frame t carries two streams:

* the *key/value path* ("tokens"): the frame's own codes plus the time embedding
  of t, passed through the per-frame U-net blocks; it supplies keys and values to
  the temporal attention of later frames and depends on frame t alone;
* the *query path*: the same codes plus the embedding of t + 1, which attends
  causally (frames 0..t) to the key/value path and becomes the prediction of
  frame t + 1.

Because the key/value path of a frame never sees another frame, its keys and
values are computed once per frame and cached (:class:`KVCache`); an
autoregressive step (:meth:`WorldTransformer.step`) runs both paths of the one
new frame. Teacher forcing is the same ``step`` over all T frames at once with a
causal mask.

Shape letters: B batch, T frames, H W latent plane, C channels, K codes, E ego width.

Tokens rearranged for attention are made contiguous before they reach ``F.linear``: a
permuted (N, L, C) input sends a bf16 linear into a batched-matmul path about 100x
slower than the plain matmul (fp32 copies it anyway, so its results do not change).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import Tensor, nn

from occplan.constants import CMD_STRAIGHT, GRID_SHAPE, LIDAR2EGO_TRANSLATION, VOXEL_SIZE
from occplan.errors import DataError
from occplan.geometry import ARC_MAX_TURN, ARC_REGULARIZATION
from worldmodel.config import DISP_DIM, NUM_COMMANDS, TransformerConfig

DEFAULT_COMMAND = CMD_STRAIGHT  # conditioning command used when none is given


class Attention(nn.Module):
    """Multi-head attention with nn.MultiheadAttention's parameter layout, on SDPA.

    Keys/values and queries are projected separately so that keys/values can be
    cached. Boolean causal masks: query i (absolute frame ``q_start + i``) sees
    key frames 0 .. q_start + i.
    """

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.dim, self.heads = dim, heads
        self.in_proj_weight = nn.Parameter(torch.empty(3 * dim, dim))
        self.in_proj_bias = nn.Parameter(torch.zeros(3 * dim))
        self.out_proj = nn.Linear(dim, dim)
        nn.init.xavier_uniform_(self.in_proj_weight)
        nn.init.zeros_(self.out_proj.bias)

    def project_q(self, x: Tensor) -> Tensor:  # (N, L, C) -> (N, heads, L, C/heads)
        d = self.dim
        q = F.linear(x, self.in_proj_weight[:d], self.in_proj_bias[:d])
        return rearrange(q, "n l (h c) -> n h l c", h=self.heads)

    def project_kv(self, x: Tensor) -> tuple[Tensor, Tensor]:  # (N, L, C) -> 2 x (N, h, L, c)
        d = self.dim
        kv = F.linear(x, self.in_proj_weight[d:], self.in_proj_bias[d:])
        k, v = rearrange(kv, "n l (two h c) -> two n h l c", two=2, h=self.heads)
        return k, v

    def attend(self, q: Tensor, k: Tensor, v: Tensor, q_start: int | None) -> Tensor:
        """q (N, h, Lq, c), k/v (N, h, Lk, c) -> (N, Lq, C). ``q_start=None``: no mask."""
        lq, lk = q.shape[2], k.shape[2]
        if q_start is None or (lq == 1 and q_start == lk - 1):
            out = F.scaled_dot_product_attention(q, k, v)
        elif q_start == 0 and lq == lk:
            out = F.scaled_dot_product_attention(q, k, v, is_causal=True)
        else:
            qi = torch.arange(lq, device=q.device)[:, None] + q_start
            mask = torch.arange(lk, device=q.device)[None, :] <= qi  # (Lq, Lk) True = attend
            out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        return self.out_proj(rearrange(out, "n h l c -> n l (h c)").contiguous())

    def forward(self, x: Tensor, context: Tensor) -> Tensor:
        """Unmasked attention of ``x`` (N, Lq, C) over ``context`` (N, Lk, C)."""
        k, v = self.project_kv(context)
        return self.attend(self.project_q(x), k, v, q_start=None)


class FFN(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


def mlp2(c_in: int, c_out: int) -> nn.Sequential:
    """Linear-ReLU-Linear-ReLU (ego token between scales)."""
    return nn.Sequential(nn.Linear(c_in, c_out), nn.ReLU(), nn.Linear(c_out, c_out), nn.ReLU())


class TemporalLayer(nn.Module):
    """Causal temporal attention per spatial position + FFN, post-norm."""

    def __init__(self, dim: int, config: TransformerConfig):
        super().__init__()
        self.attn = Attention(dim, config.num_heads) if config.temporal_attention else None
        self.norm1 = nn.LayerNorm(dim, eps=config.norm_eps)
        self.ffn = FFN(dim, config.ffn_mult * dim)
        self.norm2 = nn.LayerNorm(dim, eps=config.norm_eps)

    def forward(self, q: Tensor, kv: tuple[Tensor, Tensor] | None, q_start: int) -> Tensor:
        """q (N, Tq, C) query frames starting at absolute frame ``q_start``; kv cached keys."""
        if self.attn is not None:
            q = q + self.attn.attend(self.attn.project_q(q), *kv, q_start=q_start)
        q = self.norm1(q)
        return self.norm2(q + self.ffn(q))


class EgoLayer(nn.Module):
    """Ego token: causal temporal attention over ego tokens, cross attention to its frame's
    scene queries, FFN; post-norm after each."""

    def __init__(self, dim: int, config: TransformerConfig):
        super().__init__()
        heads = config.num_heads
        self.temporal = Attention(dim, heads) if config.ego_temporal_attention else None
        self.norm1 = nn.LayerNorm(dim, eps=config.norm_eps)
        self.cross = Attention(dim, heads)
        self.norm2 = nn.LayerNorm(dim, eps=config.norm_eps)
        self.ffn = FFN(dim, config.ffn_mult * dim)
        self.norm3 = nn.LayerNorm(dim, eps=config.norm_eps)

    def forward(self, e: Tensor, kv: tuple[Tensor, Tensor] | None, q_start: int,
                scene: Tensor) -> Tensor:
        """e (B, Tq, C) ego queries; scene (B*Tq, H*W, C) scene queries of the same frames."""
        b, t, _ = e.shape
        if self.temporal is not None:
            e = e + self.temporal.attend(self.temporal.project_q(e), *kv, q_start=q_start)
        e = self.norm1(e)
        e = rearrange(e, "b t c -> (b t) 1 c")
        e = self.norm2(e + self.cross(e, scene))
        e = self.norm3(e + self.ffn(e))
        return rearrange(e, "(b t) 1 c -> b t c", b=b, t=t)


class SpatialBlock(nn.Module):
    """Per-frame residual conv block: LayerNorm over ``norm_shape`` ((H, W) or (C, H, W)),
    conv-ReLU-conv, shortcut, ReLU. ``kernel=1`` is the "w/o spatial mixing" ablation."""

    def __init__(self, norm_shape: tuple[int, ...], c_in: int, c_out: int, kernel: int,
                 eps: float):
        super().__init__()
        pad = kernel // 2
        self.ln = nn.LayerNorm(norm_shape, eps=eps)
        self.conv1 = nn.Conv2d(c_in, c_out, kernel, 1, pad)
        self.conv2 = nn.Conv2d(c_out, c_out, kernel, 1, pad)
        self.shortcut = nn.Conv2d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: Tensor) -> Tensor:  # (N, C_in, H, W) -> (N, C_out, H, W)
        h = self.conv2(F.relu(self.conv1(self.ln(x))))
        return F.relu(h + self.shortcut(x))


class DownStage(nn.Module):
    """Encoder scale: ego layers, ego MLP, temporal layers, spatial blocks, 2x2 stride-2 conv."""

    def __init__(self, c_in: int, c_out: int, hw: tuple[int, int], config: TransformerConfig,
                 kernel: int):
        super().__init__()
        eps = config.norm_eps
        self.temporal = nn.ModuleList(TemporalLayer(c_in, config)
                                      for _ in range(config.temporal_layers))
        self.spatial = nn.Sequential(SpatialBlock(hw, c_in, c_out, kernel, eps),
                                     SpatialBlock(hw, c_out, c_out, kernel, eps))
        self.down = nn.Conv2d(c_out, c_out, 2, 2)
        if config.use_ego:
            self.ego = nn.ModuleList(EgoLayer(c_in, config) for _ in range(config.ego_layers))
            self.ego_mlp = mlp2(c_in, c_out)


class UpStage(nn.Module):
    """Decoder scale: 2x2 transposed conv, skip concat, temporal layers, ego (up, concat,
    layers, MLP), spatial blocks."""

    def __init__(self, c_prev: int, c_out: int, hw: tuple[int, int], config: TransformerConfig,
                 kernel: int):
        super().__init__()
        eps = config.norm_eps
        agg = 2 * c_out
        self.up = nn.ConvTranspose2d(c_prev, c_out, 2, 2)
        self.temporal = nn.ModuleList(TemporalLayer(agg, config)
                                      for _ in range(config.temporal_layers))
        self.spatial = nn.Sequential(SpatialBlock((agg, *hw), agg, c_out, kernel, eps),
                                     SpatialBlock((c_out, *hw), c_out, c_out, kernel, eps))
        if config.use_ego:
            self.ego_up = nn.Linear(c_prev, c_out)
            self.ego = nn.ModuleList(EgoLayer(agg, config) for _ in range(config.ego_layers))
            self.ego_mlp = mlp2(agg, c_out)


def up_and_concat(stage: UpStage, x: Tensor, skip: Tensor) -> Tensor:
    """Upsample (N, C', h, w), zero-pad to the skip's (H, W) (centre split), concat channels."""
    x = stage.up(x)
    dh, dw = skip.shape[-2] - x.shape[-2], skip.shape[-1] - x.shape[-1]
    x = F.pad(x, [dw // 2, dw - dw // 2, dh // 2, dh - dh // 2])
    return torch.cat([x, skip], dim=1)


@dataclass
class KVCache:
    """Keys/values of the key/value path of frames 0 .. length-1.

    ``scene[s][l]`` = (k, v), each (B*H_s*W_s, heads, length, c) for stage s (down stages,
    then up stages) and temporal layer l; ``ego[s][l]`` = (k, v), each (B, heads, length, c).
    An entry is None where an ablation removed that attention.
    """

    scene: list[list[tuple[Tensor, Tensor]]] = field(default_factory=list)
    ego: list[list[tuple[Tensor, Tensor]]] = field(default_factory=list)
    length: int = 0
    fill: dict = field(default_factory=dict, repr=False)
    """Filled length of each time buffer the entries view (:func:`_append`), shared by the
    caches extended from one another."""

    def extend(self, other: KVCache) -> KVCache:
        """Concatenate ``other`` (later frames) along time; returns a new cache."""
        if not self.scene:
            return other

        def cat(a, b):
            return [_extend(sa, sb, self.fill) for sa, sb in zip(a, b, strict=True)]

        return KVCache(cat(self.scene, other.scene), cat(self.ego, other.ego),
                       self.length + other.length, self.fill)


def acceleration_prior(disp: Tensor, prev_disp: Tensor, eps: float = 1e-6) -> Tensor:
    """Constant-acceleration extrapolation of a displacement (..., 2) [m] per frame: the
    direction of ``disp``, the speed extrapolated from ``prev_disp`` (..., 2) and clipped
    at zero, ``|d| -> max(2 |d| - |d_prev|, 0)`` (a stopping car stays stopped)."""
    speed = disp.norm(dim=-1, keepdim=True)
    target = torch.relu(2.0 * speed - prev_disp.norm(dim=-1, keepdim=True))
    return disp * (target / speed.clamp_min(eps))


OCC3D_EXTENT = (GRID_SHAPE[0] * VOXEL_SIZE, GRID_SHAPE[1] * VOXEL_SIZE)
"""[m] x / y extent of the Occ3D grid (centred on the ego)."""


def motion_source_cells(disp: Tensor, latent_shape: tuple[int, int],
                        extent: tuple[float, float] = OCC3D_EXTENT) -> tuple[Tensor, Tensor]:
    """Where each latent cell of the next frame was in the current one.

    disp (..., 2) [m]: the ego's lidar-origin displacement INTO the next frame, in the
    next frame's lidar frame (x right, y forward; the clean protocol's convention). The
    latent grid (H, W) tiles ``extent`` [m] (x, y) of each frame's ego frame, centred on
    its origin (the Occ3D grid). The heading change is read from ``disp`` as
    :func:`occplan.geometry.step_heading_change` does (the same formula, in torch); a point
    q of the next ego frame sits at ``l + R(dpsi) (d_ego - l + q)`` in the current one (l:
    the lidar's ego-frame position). Returns the flat source cell (..., H*W) long and
    whether it lies inside the grid (..., H*W) bool.
    """
    h, w = latent_shape
    cx, cy = extent[0] / h, extent[1] / w  # [m] latent cell
    x0, y0 = -0.5 * extent[0], -0.5 * extent[1]  # [m] grid corner
    a = LIDAR2EGO_TRANSLATION[0]
    e_x, e_y = disp[..., 1], -disp[..., 0]  # ego frame (x forward, y left)
    q = e_x - 2.0 * a  # the arc rule's turn estimate (occplan.geometry.step_heading_change)
    turn = (-2.0 * torch.atan(e_y * q / (q * q + ARC_REGULARIZATION**2))).clamp(
        -ARC_MAX_TURN, ARC_MAX_TURN)
    c, s = torch.cos(turn)[..., None], torch.sin(turn)[..., None]  # (..., 1)
    gx = x0 + cx * (torch.arange(h, device=disp.device, dtype=disp.dtype) + 0.5)
    gy = y0 + cy * (torch.arange(w, device=disp.device, dtype=disp.dtype) + 0.5)
    qx = gx[:, None].expand(h, w).reshape(-1) + (e_x - a)[..., None]  # (..., H*W)
    qy = gy[None, :].expand(h, w).reshape(-1) + e_y[..., None]
    px = a + c * qx - s * qy
    py = c * qy + s * qx
    i = torch.floor((px - x0) / cx).long()
    j = torch.floor((py - y0) / cy).long()
    inside = (i >= 0) & (i < h) & (j >= 0) & (j < w)
    return i.clamp(0, h - 1) * w + j.clamp(0, w - 1), inside


class WorldTransformer(nn.Module):
    """OccWorld's generative transformer, ego encoder and ego decoder.

    ``code_lookup`` maps code indices (..., H, W) to code vectors (..., C, H, W): the
    tokenizer's codebook, shared (not owned: the transformer's parameters exclude it,
    so freezing the tokenizer is ``tokenizer.requires_grad_(False)``).
    """

    def __init__(self, config: TransformerConfig, codebook_size: int,
                 latent_shape: tuple[int, int], code_lookup: Callable[[Tensor], Tensor],
                 extent: tuple[float, float] = OCC3D_EXTENT):  # fmt: skip
        super().__init__()
        self.config = config
        self.extent = tuple(extent)  # [m] x / y tiled by the latent grid (copy-prior warp)
        self.codebook_size = codebook_size
        self.latent_shape = tuple(latent_shape)
        self._code_lookup = code_lookup
        ch = config.channels
        kernel = 3 if config.spatial_mixing else 1
        n_embed = config.max_frames + 1
        self.time_embed = nn.Embedding(n_embed, ch[0])
        h, w = self.latent_shape
        sizes = [(h, w)]
        for _ in range(len(ch) - 1):
            sizes.append((sizes[-1][0] // 2, sizes[-1][1] // 2))
        if min(sizes[-1]) < 1:
            raise ValueError(f"latent {self.latent_shape} too small for {len(ch)} scales")
        self.down_stages = nn.ModuleList(
            DownStage(ch[max(s - 1, 0)], ch[s], sizes[s], config, kernel)
            for s in range(len(ch) - 1))
        self.mid = nn.Sequential(
            SpatialBlock((ch[-2], *sizes[-1]), ch[-2], ch[-1], kernel, config.norm_eps),
            SpatialBlock((ch[-1], *sizes[-1]), ch[-1], ch[-1], kernel, config.norm_eps))
        self.up_stages = nn.ModuleList(
            UpStage(ch[s + 1], ch[s], sizes[s], config, kernel)
            for s in reversed(range(len(ch) - 1)))
        self.conv_out = nn.Conv2d(ch[0], codebook_size, 3, 1, 1)
        if config.use_ego:
            e = config.ego_dim
            self.ego_time_embed = nn.Embedding(n_embed, e)
            self.ego_encoder = nn.Sequential(
                nn.Linear(DISP_DIM + NUM_COMMANDS, e), nn.ReLU(), nn.Linear(e, e))
            self.ego_mid = mlp2(ch[-2], ch[-1])
            self.ego_out = nn.Linear(ch[0], e)
            self.ego_decoder = nn.Sequential(
                nn.Linear(e, e), nn.ReLU(), nn.Linear(e, NUM_COMMANDS * DISP_DIM))
            if config.ego_residual:  # start at the constant-velocity prior
                nn.init.zeros_(self.ego_decoder[-1].weight)
                nn.init.zeros_(self.ego_decoder[-1].bias)
        if config.code_copy_logit > 0:
            self.copy_logit = nn.Parameter(torch.tensor(float(config.code_copy_logit)))
        if config.code_still_logit > 0:
            self.still_logit = nn.Parameter(torch.tensor(float(config.code_still_logit)))

    def add_copy_prior(self, logits: Tensor, indices: Tensor, disp: Tensor | None = None,
                       prev_disp: Tensor | None = None) -> Tensor:  # fmt: skip
        """Code logits (B, T, K, H, W) of the frames after those with ``indices`` (B, T, H, W)
        plus the copy logit on each position's input code (unchanged when it is off).

        With ``code_copy_warp``, the input code is taken from where the position was in the
        input frame (:func:`motion_source_cells`, nothing where that is off the grid), the
        ego motion being the constant-acceleration prior of the input frames' displacements
        ``disp`` (B, T, 2) [m] and ``prev_disp`` (B, T, 2), the frames' before; with
        ``code_still_logit`` a second learned logit goes to the unwarped input code.
        """
        if self.config.code_copy_logit <= 0:
            return logits
        idx = still = indices.long()
        valid = None
        if self.config.code_copy_warp:
            if disp is None or prev_disp is None:
                raise DataError("add_copy_prior: code_copy_warp needs the input displacements")
            b, t, h, w = idx.shape
            ahead = acceleration_prior(disp.to(torch.float32), prev_disp.to(torch.float32))
            src, valid = motion_source_cells(ahead, (h, w), self.extent)  # (B, T, H*W)
            idx = idx.reshape(b, t, h * w).gather(2, src).reshape(b, t, h, w)
            valid = valid.reshape(b, t, 1, h, w)
        logits = self._add_code_logit(logits, idx, self.copy_logit, valid)
        if self.config.code_still_logit > 0:
            logits = self._add_code_logit(logits, still, self.still_logit)
        return logits

    def _add_code_logit(self, logits: Tensor, idx: Tensor, weight: Tensor,
                        valid: Tensor | None = None) -> Tensor:  # fmt: skip
        """``logits`` (B, T, K, H, W) plus ``weight`` on code ``idx`` (B, T, H, W) of each
        position, where ``valid`` (B, T, 1, H, W) holds (everywhere when None)."""
        # weight * one-hot added at one code per position: the other logits gain an exact
        # 0, so a scatter of the weight gives the same values without the (B, T, K, H, W)
        # one-hot tensor
        b, t, h, w = idx.shape
        gain = weight.to(logits.dtype).expand(b, t, 1, h, w)
        if valid is not None:
            gain = gain * valid.to(logits.dtype)
        return logits.scatter_add(2, idx[:, :, None].long(), gain)

    # --- inputs -------------------------------------------------------------------------
    def lookup(self, indices: Tensor) -> Tensor:
        """(B, T, H, W) code indices -> (B, T, C, H, W) code vectors (tokenizer codebook)."""
        return self._code_lookup(indices)

    def encode_ego(self, disp: Tensor, command: Tensor | None) -> Tensor | None:
        """disp (B, T, 2) [m] lidar frame, command (B, T, 3) one-hot or None -> (B, T, E)."""
        if not self.config.use_ego:
            return None
        if command is None:
            command = default_command(disp.shape[:-1], disp)
        return self.ego_encoder(torch.cat([disp, command.to(disp.dtype)], dim=-1))

    def decode_ego(self, ego_out: Tensor, disp: Tensor, prev_disp: Tensor | None = None
                   ) -> Tensor:  # fmt: skip
        """(B, T, E) ego outputs of frames whose input displacements are ``disp`` (B, T, 2)
        [m] -> (B, T, 3, 2) displacement [m] of the next frame per command mode
        (with ``ego_residual``: the prior plus the decoded correction; the prior is
        ``disp``, or with ``ego_acceleration`` :func:`acceleration_prior` of ``disp`` and
        ``prev_disp`` (B, T, 2), the displacements of the frames before, default ``disp``)."""
        modes = self.ego_decoder(ego_out).reshape(*ego_out.shape[:-1], NUM_COMMANDS, DISP_DIM)
        if self.config.ego_residual:
            prior = disp.to(modes.dtype)
            if self.config.ego_acceleration:
                prev = prior if prev_disp is None else prev_disp.to(modes.dtype)
                prior = acceleration_prior(prior, prev)
            modes = modes + prior.unsqueeze(-2)
        return modes

    # --- the two paths ------------------------------------------------------------------
    def kv_path(self, codes: Tensor, ego: Tensor | None, t0: int) -> KVCache:
        """Keys/values of frames t0 .. t0+T-1 from their codes (B, T, C, H, W) and ego
        tokens (B, T, E); each frame independently of the others."""
        b, t = codes.shape[:2]
        self._check_time(t0 + t - 1)
        x = codes + self.time_embed.weight[t0:t0 + t, :, None, None]
        x = rearrange(x, "b t c h w -> (b t) c h w")
        if ego is not None:
            ego = ego + self.ego_time_embed.weight[t0:t0 + t]
        cache = KVCache(length=t)
        skips, ego_skips = [], []
        for stage in self.down_stages:
            if ego is not None:
                cache.ego.append([layer.temporal.project_kv(ego) if layer.temporal else None
                                  for layer in stage.ego])
                ego = stage.ego_mlp(ego)
                ego_skips.append(ego)
            cache.scene.append(self._scene_kv(stage, x, b))
            x = stage.spatial(x)
            skips.append(x)
            x = stage.down(x)
        x = self.mid(x)
        if ego is not None:
            ego = self.ego_mid(ego)
        last = len(self.up_stages) - 1
        for i, stage in enumerate(self.up_stages):
            x = up_and_concat(stage, x, skips.pop())
            cache.scene.append(self._scene_kv(stage, x, b))
            if ego is not None:
                ego = torch.cat([stage.ego_up(ego), ego_skips.pop()], dim=-1)
                cache.ego.append([layer.temporal.project_kv(ego) if layer.temporal else None
                                  for layer in stage.ego])
            if i < last:  # the last stage's outputs on this path are never used
                x = stage.spatial(x)
                if ego is not None:
                    ego = stage.ego_mlp(ego)
        return cache

    def step(self, codes: Tensor, ego: Tensor | None, t0: int,
             cache: KVCache) -> tuple[Tensor, Tensor | None, KVCache]:
        """Frames t0 .. t0+T-1 (codes (B, T, C, H, W), ego tokens (B, T, E)) given ``cache``
        of frames 0 .. t0-1: append their keys/values and run their query path.

        Equivalent to the key/value path of these frames, appended to ``cache``, then their
        query path (attending causally to the whole cache), with the per-frame
        blocks that both paths share (spatial blocks, resampling, ego MLPs) run as one batch.
        Returns code logits (B, T, K, H, W), ego outputs (B, T, E) and the extended cache.
        """
        b, t = codes.shape[:2]
        self._check_time(t0 + t)
        if cache.length != t0:
            raise ValueError(f"cache holds {cache.length} frames, expected {t0}")
        emb = self.time_embed.weight
        x = torch.cat([codes + emb[t0 + 1:t0 + t + 1, :, None, None],  # query path
                       codes + emb[t0:t0 + t, :, None, None]])  # key/value path
        x = rearrange(x, "pb t c h w -> (pb t) c h w")  # (2*B*T, C, H, W): queries first
        nq = b * t
        e = None
        if ego is not None:
            eemb = self.ego_time_embed.weight
            e = torch.cat([ego + eemb[t0 + 1:t0 + t + 1], ego + eemb[t0:t0 + t]])  # (2B, T, E)
        out = KVCache(length=t0 + t, fill=cache.fill)
        old_scene = cache.scene or [None] * (2 * len(self.down_stages))
        old_ego = cache.ego or [None] * (2 * len(self.down_stages))
        skips, ego_skips = [], []
        n_down = len(self.down_stages)
        for s, stage in enumerate(self.down_stages):
            if e is not None:
                kvs = _extend(old_ego[s], [layer.temporal.project_kv(e[b:]) if layer.temporal
                                           else None for layer in stage.ego], out.fill)
                out.ego.append(kvs)
                eq = self._ego_layers(stage, e[:b], kvs, t0, x[:nq])
                e = stage.ego_mlp(torch.cat([eq, e[b:]]))
                ego_skips.append(e)
            kvs = _extend(old_scene[s], self._scene_kv(stage, x[nq:], b), out.fill)
            out.scene.append(kvs)
            x = torch.cat([self._scene_layers(stage, x[:nq], kvs, t0, b), x[nq:]])
            x = stage.spatial(x)
            skips.append(x)
            x = stage.down(x)
        x = self.mid(x)
        if e is not None:
            e = self.ego_mid(e)
        last = len(self.up_stages) - 1
        for i, stage in enumerate(self.up_stages):
            s = n_down + i
            x = up_and_concat(stage, x, skips.pop())
            kvs = _extend(old_scene[s], self._scene_kv(stage, x[nq:], b), out.fill)
            out.scene.append(kvs)
            xq = self._scene_layers(stage, x[:nq], kvs, t0, b)
            if e is not None:
                e = torch.cat([stage.ego_up(e), ego_skips.pop()], dim=-1)
                kvs = _extend(old_ego[s], [layer.temporal.project_kv(e[b:]) if layer.temporal
                                           else None for layer in stage.ego], out.fill)
                out.ego.append(kvs)
                eq = self._ego_layers(stage, e[:b], kvs, t0, xq)
                e = stage.ego_mlp(eq if i == last else torch.cat([eq, e[b:]]))
            # the key/value path ends at the last stage's attention input
            x = stage.spatial(xq if i == last else torch.cat([xq, x[nq:]]))
        logits = rearrange(self.conv_out(x), "(b t) k h w -> b t k h w", b=b)
        return logits, (self.ego_out(e) if e is not None else None), out

    def _scene_kv(self, stage, x: Tensor, b: int) -> list[tuple[Tensor, Tensor] | None]:
        tokens = rearrange(x, "(b t) c h w -> (b h w) t c", b=b).contiguous()
        return [layer.attn.project_kv(tokens) if layer.attn is not None else None
                for layer in stage.temporal]

    def _scene_layers(self, stage, x: Tensor, kvs, t0: int, b: int) -> Tensor:
        h, w = x.shape[-2:]
        q = rearrange(x, "(b t) c h w -> (b h w) t c", b=b).contiguous()
        for layer, kv in zip(stage.temporal, kvs, strict=True):
            q = layer(q, kv, t0)
        return rearrange(q, "(b h w) t c -> (b t) c h w", b=b, h=h, w=w)

    def _ego_layers(self, stage, ego: Tensor, kvs, t0: int, x: Tensor) -> Tensor:
        scene = rearrange(x, "n c h w -> n (h w) c").contiguous()
        for layer, kv in zip(stage.ego, kvs, strict=True):
            ego = layer(ego, kv, t0, scene)
        return ego

    def _check_time(self, last_index: int) -> None:
        if last_index > self.config.max_frames:
            raise DataError(f"frame index {last_index} exceeds the {self.config.max_frames + 1} "
                            f"time embeddings (max_frames={self.config.max_frames})")

    # --- teacher forcing ------------------------------------------------------------------
    def forward_codes(self, codes: Tensor, ego: Tensor | None) -> tuple[Tensor, Tensor | None]:
        """All-frames pass: codes (B, T, C, H, W), ego tokens (B, T, E) ->
        code logits (B, T, K, H, W), ego outputs (B, T, E); output t predicts frame t+1."""
        logits, ego_out, _ = self.step(codes, ego, 0, KVCache())
        return logits, ego_out

    def forward(self, indices: Tensor, disp: Tensor,
                command: Tensor | None = None) -> tuple[Tensor, Tensor | None]:
        """Teacher forcing: indices (B, T, H, W) long, disp (B, T, 2) [m] (displacement of
        frame t, lidar frame), command (B, T, 3) one-hot or None (-> straight).

        Returns code logits (B, T, H, W, K) and displacement modes (B, T, 3, 2) [m]
        (None without ego); output t predicts frame t + 1 and depends on inputs 0..t only.
        """
        self.check_inputs(indices, disp, command)
        codes = self.lookup(indices.long())
        logits, ego_out = self.forward_codes(codes, self.encode_ego(disp, command))
        prev = torch.cat([disp[:, :1], disp[:, :-1]], dim=1)  # frame 0: its own
        logits = self.add_copy_prior(logits, indices, disp, prev)
        modes = None
        if ego_out is not None:
            modes = self.decode_ego(ego_out, disp, prev)
        return logits.permute(0, 1, 3, 4, 2), modes

    def check_inputs(self, indices: Tensor, disp: Tensor, command: Tensor | None) -> None:
        """Raise DataError on malformed teacher-forcing inputs."""
        h, w = self.latent_shape
        if indices.dim() != 4 or tuple(indices.shape[2:]) != (h, w):
            raise DataError(f"indices: expected (B, T, {h}, {w}), got {tuple(indices.shape)}")
        if indices.dtype.is_floating_point:
            raise DataError(f"indices: expected integer code ids, got {indices.dtype}")
        if int(indices.min()) < 0 or int(indices.max()) >= self.codebook_size:
            raise DataError(f"indices: must lie in [0, {self.codebook_size - 1}]")
        b, t = indices.shape[:2]
        if t > self.config.max_frames:
            raise DataError(f"indices: T={t} exceeds max_frames={self.config.max_frames}")
        check_ego_inputs(disp, command, b, t)


def _extend(old: list | None, new: list, fill: dict) -> list:
    """Concatenate per-layer (k, v) lists along time (None entries: ablated attention);
    ``fill``: the caches' buffer lengths (:func:`_append`)."""
    if old is None:
        return new
    return [None if o is None else (_append(o[0], n[0], fill), _append(o[1], n[1], fill))
            for o, n in zip(old, new, strict=True)]


KV_ROOM = 8
"""Frames of spare room a key/value buffer gets when it is (re)allocated: an
autoregressive rollout of 5 history and 6 future frames copies its cache once."""


def _append(old: Tensor, new: Tensor, fill: dict) -> Tensor:
    """``old`` (N, h, L, c) then ``new`` (N, h, Ln, c) along time, as ``torch.cat`` gives them.

    An autoregressive step appends one frame to every cached key and value; concatenating
    copies the whole cache each time. Instead, when ``old`` is the filled part of a time
    buffer with room left and nothing was appended to that buffer since (``fill`` maps each
    buffer's address to (buffer, length filled)), ``new`` is written into the room and the longer
    view returned; otherwise both go into a new buffer with :data:`KV_ROOM` frames of room.
    A cache that was extended is thus never changed, and attention reads the same values
    through the view (the strided time axis). With autograd recording, plain ``torch.cat``.
    """
    if torch.is_grad_enabled() and (old.requires_grad or new.requires_grad):
        return torch.cat([old, new], 2)
    n, h, length, c = old.shape
    total = length + new.shape[2]
    entry = fill.get(old.untyped_storage().data_ptr())
    cap = old.stride(1) // c if c else 0
    if (entry is not None and entry[1] == length and old.storage_offset() == 0
            and total <= cap and old.stride() == (h * cap * c, cap * c, c, 1)):
        buf = entry[0]
        out = old.as_strided((n, h, total, c), old.stride())
    else:
        buf = old.new_empty(n, h, total + KV_ROOM, c)
        buf[:, :, :length] = old
        out = buf[:, :, :total]
    out[:, :, length:] = new
    fill[buf.untyped_storage().data_ptr()] = (buf, total)  # holds buf: its address stays its
    return out


def default_command(batch_shape: tuple[int, ...], like: Tensor) -> Tensor:
    """One-hot DEFAULT_COMMAND (straight) of shape (*batch_shape, 3)."""
    cmd = torch.zeros(*batch_shape, NUM_COMMANDS, dtype=like.dtype, device=like.device)
    cmd[..., DEFAULT_COMMAND] = 1
    return cmd


def check_ego_inputs(disp: Tensor, command: Tensor | None, b: int, t: int,
                     what: str = "") -> None:
    """disp (B, T, 2) finite float; command None or (B, T, 3) one-hot."""
    if not isinstance(disp, Tensor) or tuple(disp.shape) != (b, t, DISP_DIM):
        shape = tuple(disp.shape) if isinstance(disp, Tensor) else type(disp).__name__
        raise DataError(f"{what}disp: expected shape ({b}, {t}, {DISP_DIM}), got {shape}")
    if not disp.dtype.is_floating_point:
        raise DataError(f"{what}disp: expected a float tensor [m], got {disp.dtype}")
    if not bool(torch.isfinite(disp).all()):
        raise DataError(f"{what}disp: contains NaN or inf")
    if command is None:
        return
    if not isinstance(command, Tensor) or tuple(command.shape) != (b, t, NUM_COMMANDS):
        shape = tuple(command.shape) if isinstance(command, Tensor) else type(command).__name__
        raise DataError(f"{what}command: expected shape ({b}, {t}, {NUM_COMMANDS}), got {shape}")
    c = command.float()
    if not bool(((c == 0) | (c == 1)).all()) or not bool((c.sum(-1) == 1).all()):
        raise DataError(f"{what}command: must be one-hot [right, left, straight] per frame")


__all__ = ["DEFAULT_COMMAND", "KVCache", "WorldTransformer"]
