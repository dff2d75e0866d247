"""Autoregressive occupancy + ego forecasts from an :class:`OccWorld` model.

The :class:`Forecaster` encodes only the history frames, computes the key/value
path of each frame once (:class:`worldmodel.transformer.KVCache`) and runs both
paths of one frame per step, feeding back the argmax code of every latent
position and the displacement of the selected command mode, as the published
evaluation does. ``use_cache=False`` recomputes every frame at every step (the
reference's procedure); both give the same outputs.

Work that depends on a frame alone is not repeated across calls: the tokenizer's code
indices of each history frame are kept in a bounded LRU (:class:`FrameCodeCache`) keyed
by a digest of the frame's class ids, so a caller that walks a scene (an evaluation, a
closed-loop replan every 0.5 s) encodes one new frame per call instead of five. The
tokenizer runs one frame at a time, so a frame's codes and decoded classes are the same
bits whichever frames share its call, cached or not, batched or not. The keys/values of
the transformer are not reusable across calls: they carry the frame's position in the
window (its time embedding).

Sampled futures (:class:`SamplingConfig`, :class:`SampledForecast`): ``K`` futures per
window in one batched rollout. The history is encoded once and its first step (the
keys/values of every history frame and the logits of the first future frame, which do
not depend on the sample) runs once per window; the cache and the first logits are then
repeated ``K`` times and the remaining steps and the decoder run on ``B * K`` rows. Each
latent position's code is drawn from its temperature-scaled, top-k-truncated softmax by
the Gumbel-max rule, with one ``torch.Generator`` per window seeded from
(``seed``, window index in the call): the same seed gives the same samples whatever
``batch_size`` splits the call into and whether the frame cache was hit.
"""

from __future__ import annotations

import hashlib
import math
from collections import OrderedDict
from dataclasses import dataclass, fields
from numbers import Real

import numpy as np
import torch
from torch import Tensor

from occplan.errors import ConfigError, DataError
from worldmodel.config import DISP_DIM, NUM_COMMANDS
from worldmodel.model import OccWorld
from worldmodel.transformer import DEFAULT_COMMAND, KVCache, check_ego_inputs, default_command


@dataclass
class Forecast:
    """Forecast of ``S`` future frames (0.5 s apart) for a batch of ``B`` samples.

    occ: (B, S, X, Y, Z) uint8 class ids, ego frame of the current sample (None when the
        caller asked for no decode: ``Forecaster.forecast(decode=False)``).
    disp: (B, S, 2) [m] per-step ego displacement of the selected mode, each in its own
        frame's lidar frame (cumsum gives the trajectory as the reference evaluates it).
    disp_modes: (B, S, 3, 2) [m] displacement of every command mode [right, left, straight].
    mode: (B,) long, the command mode selected for ``disp`` (the given command of the last
        history frame, or DEFAULT_COMMAND = straight when the command is None).
    logits: (B, S, C, X, Y, Z) class logits, only with ``return_logits=True``.
    code_logits: (B, S, H, W, K) latent code logits, only with ``return_logits=True``.
    code_indices: (B, S, H, W) long, the argmax codes fed back.
    """

    occ: Tensor | None
    disp: Tensor | None
    disp_modes: Tensor | None
    mode: Tensor
    code_indices: Tensor
    logits: Tensor | None = None
    code_logits: Tensor | None = None

    def __post_init__(self) -> None:
        if self.code_indices.dim() != 4:
            raise DataError(f"Forecast.code_indices: expected (B, S, H, W), got "
                            f"{tuple(self.code_indices.shape)}")
        b, s = self.code_indices.shape[:2]
        if self.occ is not None and (self.occ.dtype != torch.uint8 or self.occ.dim() != 5
                                     or tuple(self.occ.shape[:2]) != (b, s)):
            raise DataError(f"Forecast.occ: expected (B, S, X, Y, Z) uint8, got "
                            f"{tuple(self.occ.shape)} {self.occ.dtype}")
        if self.disp is not None and tuple(self.disp.shape) != (b, s, DISP_DIM):
            raise DataError(f"Forecast.disp: expected ({b}, {s}, 2), got {tuple(self.disp.shape)}")
        if self.disp_modes is not None and tuple(self.disp_modes.shape) != (
                b, s, NUM_COMMANDS, DISP_DIM):
            raise DataError(f"Forecast.disp_modes: expected ({b}, {s}, 3, 2), got "
                            f"{tuple(self.disp_modes.shape)}")
        if tuple(self.mode.shape) != (b,):
            raise DataError(f"Forecast.mode: expected ({b},), got {tuple(self.mode.shape)}")


@dataclass(frozen=True)
class SamplingConfig:
    """How :meth:`Forecaster.forecast` draws sampled futures (the default, ``None`` there,
    is the single argmax rollout and its :class:`Forecast`)."""

    num_samples: int = 1
    """K >= 1: futures drawn per window, run as one batch of B * K rows."""
    temperature: float = 0.0
    """>= 0: the code logits are divided by it before the softmax; 0 takes the argmax
    (every sample is then the argmax rollout)."""
    top_k: int | None = None
    """None or >= 1: only the ``top_k`` most likely codes of each latent position can be
    drawn (1: the argmax at any temperature; >= the codebook size: no truncation)."""
    seed: int = 0
    """>= 0: seeds one generator per window from (seed, window index in the call), so the
    samples do not depend on ``batch_size`` splitting or on the frame cache."""
    include_argmax: bool = False
    """True: sample 0 of every window takes the argmax code at every position (it is the
    argmax rollout, up to the float effects of the larger batch); samples 1 .. K-1 are
    drawn as without it (the same noise). The planner uses it to keep the argmax plan
    as its reference at no extra rollout."""

    def __post_init__(self) -> None:
        k, t, top, seed = self.num_samples, self.temperature, self.top_k, self.seed
        if not _is_int(k) or k < 1:
            raise ConfigError(f"SamplingConfig.num_samples: expected an int >= 1, got {k!r}")
        if isinstance(t, bool) or not isinstance(t, Real) or not math.isfinite(t) or t < 0:
            raise ConfigError(f"SamplingConfig.temperature: expected a finite number >= 0, "
                              f"got {t!r}")
        if top is not None and (not _is_int(top) or top < 1):
            raise ConfigError(f"SamplingConfig.top_k: expected None or an int >= 1, got {top!r}")
        if not _is_int(seed) or seed < 0:
            raise ConfigError(f"SamplingConfig.seed: expected an int >= 0, got {seed!r}")
        if not isinstance(self.include_argmax, bool):
            raise ConfigError(f"SamplingConfig.include_argmax: expected a bool, got "
                              f"{self.include_argmax!r}")

    @property
    def greedy(self) -> bool:
        """True when every draw is the argmax (temperature 0 or top_k 1)."""
        return self.temperature == 0 or self.top_k == 1


def _is_int(value) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool)


@dataclass
class SampledForecast:
    """``K`` sampled forecasts of ``S`` future frames (0.5 s apart) for ``B`` windows.

    occ: (B, K, S, X, Y, Z) uint8 class ids, ego frame of the window's current sample.
    disp: (B, K, S, 2) [m] per-step ego displacement of the selected mode in each sample
        (each in its own frame's lidar frame; the ego head's output given that sample's
        scene).
    disp_modes: (B, K, S, 3, 2) [m] displacement of every command mode per sample.
    mode: (B,) long, the command mode selected for ``disp`` (the same in every sample).
    code_indices: (B, K, S, H, W) long, the drawn codes fed back.
    sampling: the settings they were drawn with.
    """

    occ: Tensor
    disp: Tensor | None
    disp_modes: Tensor | None
    mode: Tensor
    code_indices: Tensor
    sampling: SamplingConfig

    def __post_init__(self) -> None:
        if self.occ.dtype != torch.uint8 or self.occ.dim() != 6:
            raise DataError(f"SampledForecast.occ: expected (B, K, S, X, Y, Z) uint8, got "
                            f"{tuple(self.occ.shape)} {self.occ.dtype}")
        b, k, s = self.occ.shape[:3]
        if k != self.sampling.num_samples:
            raise DataError(f"SampledForecast.occ: {k} samples, expected "
                            f"{self.sampling.num_samples}")
        if self.disp is not None and tuple(self.disp.shape) != (b, k, s, DISP_DIM):
            raise DataError(f"SampledForecast.disp: expected ({b}, {k}, {s}, 2), got "
                            f"{tuple(self.disp.shape)}")
        if self.disp_modes is not None and tuple(self.disp_modes.shape) != (
                b, k, s, NUM_COMMANDS, DISP_DIM):
            raise DataError(f"SampledForecast.disp_modes: expected ({b}, {k}, {s}, 3, 2), got "
                            f"{tuple(self.disp_modes.shape)}")
        if tuple(self.mode.shape) != (b,):
            raise DataError(f"SampledForecast.mode: expected ({b},), got "
                            f"{tuple(self.mode.shape)}")


class CodeSampler:
    """Draws code indices from code logits, one generator per window (Gumbel-max rule:
    the argmax of ``logits / temperature - log E``, E = -log U ~ Exp(1), is a draw from
    the softmax; with top-k only the k largest logits of each position get noise)."""

    def __init__(self, config: SamplingConfig, first_window: int, num_windows: int,
                 device: torch.device):
        self.config = config
        self.generators = [torch.Generator(device=device).manual_seed(
            window_seed(config.seed, first_window + i)) for i in range(num_windows)]

    def draw(self, logits: Tensor) -> Tensor:
        """Code logits (B*K, T, C, H, W), rows b*K + k -> code indices (B*K, T, H, W)."""
        cfg = self.config
        if cfg.greedy:
            return logits.argmax(2)
        z = logits.float() / cfg.temperature  # (B*K, T, C, H, W)
        codes = None
        if cfg.top_k is not None and cfg.top_k < z.shape[2]:
            z, codes = z.topk(cfg.top_k, dim=2)  # (B*K, T, k, H, W) candidates
        k = cfg.num_samples
        u = torch.cat([torch.rand((k, *z.shape[1:]), generator=g, device=z.device)
                       for g in self.generators])  # (B*K, T, C or k, H, W) ~ U[0, 1)
        log_e = u.clamp_(min=torch.finfo(u.dtype).tiny).log_().neg_().log_()  # log E, finite
        pick = z.sub_(log_e).argmax(2, keepdim=True)  # (B*K, T, 1, H, W)
        idx = (pick if codes is None else codes.gather(2, pick)).squeeze(2)  # (B*K, T, H, W)
        if cfg.include_argmax:
            idx[::k] = logits[::k].argmax(2)  # sample 0 of each window
        return idx


def window_seed(seed: int, window: int) -> int:
    """64-bit generator seed of one window from the call's seed and the window's index."""
    return int(np.random.SeedSequence([int(seed), int(window)]).generate_state(1, np.uint64)[0])


def _repeat_rows(x: Tensor, k: int) -> Tensor:
    """(B, ...) -> (B*K, ...), row b*K + j a copy of row b."""
    return x.repeat_interleave(k, 0)


def _repeat_cache(cache: KVCache, b: int, k: int) -> KVCache:
    """A KVCache of B windows as one of B*K rows (scene entries are (B*H*W, h, L, c) in
    (b h w) order, ego entries (B, h, L, c))."""
    def rep(layers, per_window):
        return [None if kv is None else tuple(
            _repeat_rows(x.reshape(b, per_window(x), *x.shape[1:]), k).flatten(0, 1) for x in kv)
            for kv in layers]

    return KVCache(scene=[rep(s, lambda x: x.shape[0] // b) for s in cache.scene],
                   ego=[rep(s, lambda x: 1) for s in cache.ego], length=cache.length)


DEFAULT_FRAME_CACHE_SIZE = 32
"""Frames whose codes a :class:`Forecaster` keeps (a 5-frame window needs 5; 32 leave room
for a few interleaved scenes, at 2.5 KB of codes per frame of the shipped model)."""


def frame_key(frame: Tensor) -> bytes:
    """Digest identifying one occupancy frame (X, Y, Z) by its class ids and shape:
    BLAKE2b-128 of the uint8 bytes (about 1 ms for a 200 x 200 x 16 frame)."""
    data = frame.detach().to("cpu", torch.uint8).contiguous().numpy()
    h = hashlib.blake2b(data.tobytes(), digest_size=16)
    h.update(repr(tuple(frame.shape)).encode())
    return h.digest()


class FrameCodeCache:
    """Bounded LRU: frame digest (:func:`frame_key`) -> code indices (H, W) long.

    ``capacity`` 0 keeps nothing. ``hits`` / ``misses`` count lookups since creation or
    :meth:`clear`.
    """

    def __init__(self, capacity: int = DEFAULT_FRAME_CACHE_SIZE):
        if not isinstance(capacity, int) or capacity < 0:
            raise ValueError(f"frame cache capacity must be an int >= 0, got {capacity!r}")
        self.capacity = capacity
        self._items: OrderedDict[bytes, Tensor] = OrderedDict()
        self.hits = self.misses = 0

    def __len__(self) -> int:
        return len(self._items)

    def get(self, key: bytes) -> Tensor | None:
        idx = self._items.get(key)
        if idx is None:
            self.misses += 1
            return None
        self.hits += 1
        self._items.move_to_end(key)
        return idx

    def put(self, key: bytes, indices: Tensor) -> None:
        if self.capacity == 0:
            return
        self._items[key] = indices
        self._items.move_to_end(key)
        while len(self._items) > self.capacity:
            self._items.popitem(last=False)

    def clear(self) -> None:
        self._items.clear()
        self.hits = self.misses = 0


class Forecaster:
    """Thin stateful wrapper: validates inputs, runs the cached rollout under no_grad.

    Device and dtype come from the model's parameters; inputs are moved there. The frame
    code cache assumes the model's weights do not change while it is used: call
    :meth:`clear_frame_cache` after changing them (training does not use a Forecaster's
    cache across steps: the validation builds a fresh one).
    """

    def __init__(self, model: OccWorld, use_cache: bool = True,
                 autocast_dtype: torch.dtype | None = None,
                 frame_cache_size: int = DEFAULT_FRAME_CACHE_SIZE,
                 batch_size: int | None = None, fused_decode: bool = True):  # fmt: skip
        """``use_cache``: the key/value cache within one rollout (False: the reference's
        full recomputation, same outputs).
        ``autocast_dtype=torch.bfloat16``: opt-in mixed precision (outputs are then NOT
        those of the fp32 model; docs/worldmodel.md has its speed and agreement).
        Default None: plain fp32.
        ``frame_cache_size``: frames whose tokenizer codes are kept across calls (0: none,
        every history frame is encoded at every call; outputs are the same bits).
        ``batch_size``: windows run through the transformer together (None: all the
        windows of a call at once); the tokenizer always runs one frame at a time.
        ``fused_decode``: reduce the class logits to ids in slices (False: form them all,
        then reduce; the same ids, kept to measure against)."""
        self.model = model.eval()
        self.use_cache = use_cache
        if autocast_dtype not in (None, torch.bfloat16, torch.float16):
            raise ValueError(f"autocast_dtype must be None, bfloat16 or float16, "
                             f"got {autocast_dtype}")
        self.autocast_dtype = autocast_dtype
        if batch_size is not None and (not isinstance(batch_size, int) or batch_size < 1):
            raise ValueError(f"batch_size must be a positive int or None, got {batch_size!r}")
        self.batch_size = batch_size
        self.frame_cache = FrameCodeCache(frame_cache_size)
        self.fused_decode = fused_decode

    def clear_frame_cache(self) -> None:
        """Forget every cached frame's codes (needed after the weights change)."""
        self.frame_cache.clear()

    @property
    def device(self) -> torch.device:
        return next(self.model.parameters()).device

    def check_inputs(self, history_occ: Tensor, history_disp: Tensor,
                     command: Tensor | None, steps: int) -> None:
        cfg = self.model.config
        tok = self.model.tokenizer
        n_hist = cfg.num_history
        if not isinstance(history_occ, Tensor) or history_occ.dim() != 5:
            shape = tuple(history_occ.shape) if isinstance(history_occ, Tensor) else None
            raise DataError(f"history_occ: expected (B, {n_hist}, X, Y, Z), got {shape}")
        if history_occ.shape[1] != n_hist:
            raise DataError(f"history_occ: expected {n_hist} history frames, got "
                            f"{history_occ.shape[1]} (shape {tuple(history_occ.shape)})")
        tok.check_occupancy(history_occ, "history_occ")
        b = history_occ.shape[0]
        if cfg.transformer.use_ego or history_disp is not None:
            check_ego_inputs(history_disp, command, b, n_hist, what="history_")
        if not isinstance(steps, int) or steps < 1:
            raise DataError(f"steps: expected a positive int, got {steps!r}")
        if n_hist + steps - 1 > cfg.transformer.max_frames:
            raise DataError(f"steps={steps}: history {n_hist} + steps - 1 exceeds max_frames "
                            f"{cfg.transformer.max_frames}")

    @torch.no_grad()
    def forecast(self, history_occ: Tensor, history_disp: Tensor | None,
                 command: Tensor | None = None, steps: int | None = None,
                 return_logits: bool = False,
                 sampling: SamplingConfig | None = None,
                 layers: tuple[int, int] | None = None,
                 decode: bool = True) -> Forecast | SampledForecast:
        """Forecast ``steps`` (default num_future = 6) frames after the history.

        history_occ: (B, 5, X, Y, Z) integer class ids, oldest first, current frame last.
        history_disp: (B, 5, 2) [m] ego displacement of each history frame (lidar frame;
            see docs/worldmodel.md for the two protocols).
        command: (B, 5, 3) one-hot [right, left, straight] or None. Future frames are
            conditioned on the command of the last history frame and feed back the
            displacement of that mode. None: all three modes are still returned in
            ``disp_modes``; conditioning and feedback use DEFAULT_COMMAND (straight).
        sampling: None (default): the argmax rollout, a :class:`Forecast`. Given: its
            ``num_samples`` futures per window, a :class:`SampledForecast` (no logits;
            ``batch_size`` still counts windows, so the transformer sees up to
            ``batch_size * num_samples`` rows).
        layers: None (default): decode every height layer. (lo, hi): the planning decode
            (:meth:`decode_frames`): layers lo .. hi-1 as the full decode gives them, FREE
            above and below; codes and displacements are unchanged.
        decode: False: no occupancy at all (``Forecast.occ`` None), for a caller that needs
            only the codes and the ego modes (a planner on another occupancy source); they
            are those of the decoded forecast, bit for bit. Not with sampling or logits.
        """
        steps = self.model.config.num_future if steps is None else steps
        self.check_inputs(history_occ, history_disp, command, steps)
        if sampling is not None:
            if not isinstance(sampling, SamplingConfig):
                raise ConfigError(f"sampling: expected a SamplingConfig or None, got "
                                  f"{type(sampling).__name__}")
            if return_logits:
                raise ConfigError("return_logits: not available with sampling (the argmax "
                                  "rollout returns them)")
        if layers is not None and return_logits:
            raise ConfigError("return_logits: the logits are those of the full decode, not "
                              "available with layers")
        if not decode and (sampling is not None or return_logits or layers is not None):
            raise ConfigError("decode=False: no occupancy is decoded, so sampling, "
                              "return_logits and layers do not apply")
        b = history_occ.shape[0]
        n = b if self.batch_size is None else self.batch_size
        parts = []
        for i in range(0, b, n):
            chunk = slice(i, i + n)
            disp = history_disp[chunk] if history_disp is not None else None
            cmd = command[chunk] if command is not None else None
            sampler = None if sampling is None else CodeSampler(
                sampling, i, min(n, b - i), self.device)
            parts.append(self._forecast(history_occ[chunk], disp, cmd, steps, return_logits,
                                        sampler, layers, decode))
        return parts[0] if len(parts) == 1 else _concat(parts)

    def _forecast(self, history_occ: Tensor, history_disp: Tensor | None,
                  command: Tensor | None, steps: int, return_logits: bool,
                  sampler: CodeSampler | None = None,
                  layers: tuple[int, int] | None = None,
                  decode: bool = True) -> Forecast | SampledForecast:
        if self.autocast_dtype is None:
            return self._rollout(history_occ, history_disp, command, steps, return_logits,
                                 sampler, layers, decode)
        with torch.autocast(self.device.type, dtype=self.autocast_dtype):
            fc = self._rollout(history_occ, history_disp, command, steps, return_logits,
                               sampler, layers, decode)
        for name in ("disp", "disp_modes", "logits", "code_logits"):
            value = getattr(fc, name, None)
            if value is not None:
                setattr(fc, name, value.float())
        return fc

    @torch.no_grad()
    def encode_frames(self, occ: Tensor) -> Tensor:
        """Code indices (N, H, W) long of frames (N, X, Y, Z), one tokenizer call per frame,
        from the frame cache where a frame was seen before."""
        tok = self.model.tokenizer
        dev = self.device
        out = []
        for frame in occ:
            key = None
            if self.frame_cache.capacity:
                key = frame_key(frame) + str(self.autocast_dtype).encode()
                idx = self.frame_cache.get(key)
                if idx is not None:
                    out.append(idx)
                    continue
            idx, _ = tok.encode(frame[None].to(dev).long())
            idx = idx[0]
            if key is not None:
                self.frame_cache.put(key, idx)
            out.append(idx)
        return torch.stack(out)

    @torch.no_grad()
    def decode_frames(self, code_idx: Tensor, return_logits: bool = False,
                      layers: tuple[int, int] | None = None) -> tuple[Tensor, Tensor | None]:
        """Code indices (N, H, W) -> class ids (N, X, Y, Z) uint8 and, with
        ``return_logits``, the class logits (N, C, X, Y, Z); one tokenizer call per frame.
        Without logits the argmax is fused into the decode (no float logits are held).

        ``layers`` = (lo, hi): the planning decode, the one decode of the argmax and the
        sampled rollouts for a caller that reads a height band only (the planner's cost
        maps): layers lo .. hi-1 hold the ids of the full decode, the others FREE; the
        decoder's last conv and the class logits run on those layers only. A crop of the
        plane would not give the same ids: every GroupNorm of the decoder normalises over
        the whole plane, so only that last conv and the class dot product are local."""
        tok = self.model.tokenizer
        if layers is not None:
            if return_logits:
                raise ConfigError("decode_frames: return_logits needs the full decode "
                                  "(layers=None)")
            return torch.cat([tok.decode_classes(i[None], layers=layers) for i in code_idx]), None
        if not return_logits and self.fused_decode:
            return torch.cat([tok.decode_classes(i[None]) for i in code_idx]), None
        logits = torch.cat([tok.decode(i[None]) for i in code_idx])  # (N, C, X, Y, Z)
        return logits.argmax(1).to(torch.uint8), (logits if return_logits else None)

    def _rollout(self, history_occ: Tensor, history_disp: Tensor | None,
                 command: Tensor | None, steps: int, return_logits: bool,
                 sampler: CodeSampler | None = None,
                 layers: tuple[int, int] | None = None,
                 decode: bool = True) -> Forecast | SampledForecast:
        model = self.model
        dev = self.device
        dtype = next(model.parameters()).dtype
        occ = history_occ.to(dev)
        b, t_hist = occ.shape[:2]
        tr = model.transformer
        use_ego = tr.config.use_ego
        if use_ego:
            disp = history_disp.to(dev, dtype)
            cmd = command.to(dev, dtype) if command is not None else default_command(
                (b, t_hist), disp)
            mode = cmd[:, -1].argmax(-1)  # (B,)
            future_cmd = cmd[:, -1:]  # (B, 1, 3)
        else:
            mode = torch.full((b,), DEFAULT_COMMAND, dtype=torch.long, device=dev)

        idx_hist = self.encode_frames(occ.flatten(0, 1))
        idx_hist = idx_hist.view(b, t_hist, *idx_hist.shape[1:])  # (B, T, H, W)
        codes = tr.lookup(idx_hist)  # (B, T, C, H, W)
        ego = tr.encode_ego(disp, cmd) if use_ego else None

        k = 1 if sampler is None else sampler.config.num_samples
        mode_rows = mode  # (B*K,) after the first step
        step_logits, step_idx, step_modes = [], [], []
        cache = KVCache()
        if self.use_cache and t_hist > 1:  # keys/values of all history frames but the last
            cache = tr.kv_path(codes[:, :-1], ego[:, :-1] if use_ego else None, 0)
        q_codes, q_ego = codes[:, -1:], (ego[:, -1:] if use_ego else None)
        q_idx = idx_hist[:, -1:]
        q_disp = disp[:, -1:] if use_ego else None  # input displacement of the query frame
        q_prev = (disp[:, -2:-1] if t_hist > 1 else q_disp) if use_ego else None  # frame before
        for step in range(steps):
            t = t_hist - 1 + step  # absolute index of the query frame
            if self.use_cache:  # keys/values of frame t, then its query path
                logits, ego_out, cache = tr.step(q_codes, q_ego, t, cache)
            else:
                logits, ego_out = tr.forward_codes(codes, ego)
                logits, ego_out = logits[:, -1:], (ego_out[:, -1:] if use_ego else None)
            logits = tr.add_copy_prior(logits, q_idx, q_disp, q_prev)
            if sampler is not None and step == 0 and k > 1:  # the history ends: K rows each
                logits, ego_out = _repeat_rows(logits, k), (
                    _repeat_rows(ego_out, k) if use_ego else None)
                cache = _repeat_cache(cache, b, k) if self.use_cache else cache
                if not self.use_cache:
                    codes = _repeat_rows(codes, k)
                    ego = _repeat_rows(ego, k) if use_ego else None
                if use_ego:
                    q_disp, q_prev = _repeat_rows(q_disp, k), _repeat_rows(q_prev, k)
                    future_cmd = _repeat_rows(future_cmd, k)
                mode_rows = _repeat_rows(mode, k)
            # (B*K, 1, H, W); K = 1 without sampling
            idx = logits.argmax(2) if sampler is None else sampler.draw(logits)
            step_logits.append(logits)
            step_idx.append(idx)
            new_codes = tr.lookup(idx)
            new_ego = None
            if use_ego:
                modes = tr.decode_ego(ego_out, q_disp, q_prev)  # (B*K, 1, 3, 2)
                step_modes.append(modes)
                sel = modes[torch.arange(len(modes), device=dev), :, mode_rows]  # (B*K, 1, 2)
                new_ego = tr.encode_ego(sel, future_cmd)
                q_prev, q_disp = q_disp, sel
            if step == steps - 1:
                break
            if not self.use_cache:
                codes = torch.cat([codes, new_codes], 1)
                ego = torch.cat([ego, new_ego], 1) if use_ego else None
            q_codes, q_ego, q_idx = new_codes, new_ego, idx

        code_idx = torch.cat(step_idx, 1)  # (B*K, S, H, W)
        occ_out = class_logits = None
        if decode:
            occ_out, class_logits = self.decode_frames(code_idx.flatten(0, 1), return_logits,
                                                       layers)  # fmt: skip
            occ_out = occ_out.view(b * k, steps, *occ_out.shape[1:])  # (B*K, S, X, Y, Z)
        disp_modes = torch.cat(step_modes, 1) if use_ego else None
        disp_sel = (disp_modes[torch.arange(b * k, device=dev), :, mode_rows] if use_ego
                    else None)
        if sampler is not None:
            def per_window(x):  # (B*K, ...) -> (B, K, ...)
                return None if x is None else x.view(b, k, *x.shape[1:])

            return SampledForecast(occ=per_window(occ_out), disp=per_window(disp_sel),
                                   disp_modes=per_window(disp_modes), mode=mode,
                                   code_indices=per_window(code_idx), sampling=sampler.config)
        return Forecast(
            occ=occ_out,
            disp=disp_sel,
            disp_modes=disp_modes,
            mode=mode,
            code_indices=code_idx,
            logits=class_logits.view(b, steps, *class_logits.shape[1:]) if return_logits
            else None,  # (B, S, C, X, Y, Z)
            code_logits=torch.cat(step_logits, 1).permute(0, 1, 3, 4, 2) if return_logits
            else None,
        )


def _concat(parts: list[Forecast] | list[SampledForecast]) -> Forecast | SampledForecast:
    """One (sampled) forecast from those of consecutive batch chunks (concatenated along B)."""
    def cat(name):
        values = [getattr(p, name) for p in parts]
        if not isinstance(values[0], Tensor):
            return values[0]  # None, or the SamplingConfig every chunk shares
        return torch.cat(values)

    return type(parts[0])(**{f.name: cat(f.name) for f in fields(parts[0])})
