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
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from dataclasses import dataclass

import torch
from torch import Tensor

from occplan.errors import DataError
from worldmodel.config import DISP_DIM, NUM_COMMANDS
from worldmodel.model import OccWorld
from worldmodel.transformer import DEFAULT_COMMAND, KVCache, check_ego_inputs, default_command


@dataclass
class Forecast:
    """Forecast of ``S`` future frames (0.5 s apart) for a batch of ``B`` samples.

    occ: (B, S, X, Y, Z) uint8 class ids, ego frame of the current sample.
    disp: (B, S, 2) [m] per-step ego displacement of the selected mode, each in its own
        frame's lidar frame (cumsum gives the trajectory as the reference evaluates it).
    disp_modes: (B, S, 3, 2) [m] displacement of every command mode [right, left, straight].
    mode: (B,) long, the command mode selected for ``disp`` (the given command of the last
        history frame, or DEFAULT_COMMAND = straight when the command is None).
    logits: (B, S, C, X, Y, Z) class logits, only with ``return_logits=True``.
    code_logits: (B, S, H, W, K) latent code logits, only with ``return_logits=True``.
    code_indices: (B, S, H, W) long, the argmax codes fed back.
    """

    occ: Tensor
    disp: Tensor | None
    disp_modes: Tensor | None
    mode: Tensor
    code_indices: Tensor
    logits: Tensor | None = None
    code_logits: Tensor | None = None

    def __post_init__(self) -> None:
        b, s = self.occ.shape[:2]
        if self.occ.dtype != torch.uint8 or self.occ.dim() != 5:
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
                 return_logits: bool = False) -> Forecast:
        """Forecast ``steps`` (default num_future = 6) frames after the history.

        history_occ: (B, 5, X, Y, Z) integer class ids, oldest first, current frame last.
        history_disp: (B, 5, 2) [m] ego displacement of each history frame (lidar frame;
            see docs/worldmodel.md for the two protocols).
        command: (B, 5, 3) one-hot [right, left, straight] or None. Future frames are
            conditioned on the command of the last history frame and feed back the
            displacement of that mode. None: all three modes are still returned in
            ``disp_modes``; conditioning and feedback use DEFAULT_COMMAND (straight).
        """
        steps = self.model.config.num_future if steps is None else steps
        self.check_inputs(history_occ, history_disp, command, steps)
        b = history_occ.shape[0]
        n = b if self.batch_size is None else self.batch_size
        parts = []
        for i in range(0, b, n):
            chunk = slice(i, i + n)
            disp = history_disp[chunk] if history_disp is not None else None
            cmd = command[chunk] if command is not None else None
            parts.append(self._forecast(history_occ[chunk], disp, cmd, steps, return_logits))
        return parts[0] if len(parts) == 1 else _concat(parts)

    def _forecast(self, history_occ: Tensor, history_disp: Tensor | None,
                  command: Tensor | None, steps: int, return_logits: bool) -> Forecast:
        if self.autocast_dtype is None:
            return self._rollout(history_occ, history_disp, command, steps, return_logits)
        with torch.autocast(self.device.type, dtype=self.autocast_dtype):
            fc = self._rollout(history_occ, history_disp, command, steps, return_logits)
        for name in ("disp", "disp_modes", "logits", "code_logits"):
            value = getattr(fc, name)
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
    def decode_frames(self, code_idx: Tensor, return_logits: bool) -> tuple[Tensor,
                                                                             Tensor | None]:
        """Code indices (N, H, W) -> class ids (N, X, Y, Z) uint8 and, with
        ``return_logits``, the class logits (N, C, X, Y, Z); one tokenizer call per frame.
        Without logits the argmax is fused into the decode (no float logits are held)."""
        tok = self.model.tokenizer
        if not return_logits and self.fused_decode:
            return torch.cat([tok.decode_classes(i[None]) for i in code_idx]), None
        logits = torch.cat([tok.decode(i[None]) for i in code_idx])  # (N, C, X, Y, Z)
        return logits.argmax(1).to(torch.uint8), (logits if return_logits else None)

    def _rollout(self, history_occ: Tensor, history_disp: Tensor | None,
                 command: Tensor | None, steps: int, return_logits: bool) -> Forecast:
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
            idx = logits.argmax(2)  # (B, 1, H, W)
            step_logits.append(logits)
            step_idx.append(idx)
            new_codes = tr.lookup(idx)
            new_ego = None
            if use_ego:
                modes = tr.decode_ego(ego_out, q_disp, q_prev)  # (B, 1, 3, 2)
                step_modes.append(modes)
                sel = modes[torch.arange(b, device=dev), :, mode]  # (B, 1, 2)
                new_ego = tr.encode_ego(sel, future_cmd)
                q_prev, q_disp = q_disp, sel
            if step == steps - 1:
                break
            if not self.use_cache:
                codes = torch.cat([codes, new_codes], 1)
                ego = torch.cat([ego, new_ego], 1) if use_ego else None
            q_codes, q_ego, q_idx = new_codes, new_ego, idx

        code_idx = torch.cat(step_idx, 1)  # (B, S, H, W)
        occ_out, class_logits = self.decode_frames(code_idx.flatten(0, 1), return_logits)
        occ_out = occ_out.view(b, steps, *occ_out.shape[1:])  # (B, S, X, Y, Z)
        disp_modes = torch.cat(step_modes, 1) if use_ego else None
        disp_sel = disp_modes[torch.arange(b, device=dev), :, mode] if use_ego else None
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


def _concat(parts: list[Forecast]) -> Forecast:
    """One Forecast from forecasts of consecutive batch chunks (concatenated along B)."""
    def cat(name):
        values = [getattr(p, name) for p in parts]
        return None if values[0] is None else torch.cat(values)

    return Forecast(occ=cat("occ"), disp=cat("disp"), disp_modes=cat("disp_modes"),
                    mode=cat("mode"), code_indices=cat("code_indices"), logits=cat("logits"),
                    code_logits=cat("code_logits"))
