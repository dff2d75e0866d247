"""Map-side helpers for a smooth SDF representation (the MPC's CasADi back end owns
the spline itself).

A CasADi NLP is built once, so a spline of the SDF must have a fixed number of
coefficients whose values change per call. :func:`window_nodes` places a window of
fixed node count and spacing around a reference path (planning frame), snapped to
the spacing so that it moves in whole steps; :func:`sdf_grid` samples the cost maps
on that window at given times (time rule applied) into an :class:`SdfGrid`. The
MPC can then build one parametric B-spline on the *index* grid
``(0 .. Nx - 1) x (0 .. Ny - 1)`` and feed it ``(p - origin) / spacing`` with the
window origin as an NLP parameter and ``values`` as its coefficients.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from occplan.costmap.maps import CostMaps, _as_array
from occplan.errors import DataError


@dataclass(frozen=True, eq=False)
class SdfGrid:
    """SDF samples on a regular node grid, planning frame.

    ``values[m, a, b]`` is the SDF [m] at time ``times[m]`` [s] and node
    ``(origin[0] + a * spacing, origin[1] + b * spacing)`` [m].
    """

    times: np.ndarray
    """(M,) float64 [s]."""
    origin: tuple[float, float]
    """(x, y) [m] of node (0, 0), planning frame."""
    spacing: float
    """[m] node spacing along x and y."""
    values: np.ndarray
    """(M, Nx, Ny) float64 [m] signed distance, > 0 in free space."""

    def __post_init__(self):
        times = _as_array(self.times, "SdfGrid.times", np.float64, ndim=1)
        values = _as_array(self.values, "SdfGrid.values", np.float64, ndim=3)
        if values.shape[0] != times.shape[0] or min(values.shape[1:]) < 2:
            raise DataError(
                f"SdfGrid.values: shape {values.shape}, expected (M = {times.shape[0]}, Nx, Ny) "
                "with Nx, Ny >= 2"
            )
        if not (np.isfinite(self.spacing) and self.spacing > 0):
            raise DataError(f"SdfGrid.spacing: must be > 0, got {self.spacing}")
        object.__setattr__(self, "times", times)
        object.__setattr__(self, "values", values)
        object.__setattr__(self, "origin", (float(self.origin[0]), float(self.origin[1])))

    @property
    def x_nodes(self) -> np.ndarray:
        """(Nx,) [m] node x coordinates, planning frame."""
        return self.origin[0] + self.spacing * np.arange(self.values.shape[1])

    @property
    def y_nodes(self) -> np.ndarray:
        """(Ny,) [m] node y coordinates, planning frame."""
        return self.origin[1] + self.spacing * np.arange(self.values.shape[2])

    def covers(self, xy: np.ndarray) -> np.ndarray:
        """(M,) bool: points xy (M, 2) [m] lie within the node window."""
        xy = np.asarray(xy, dtype=np.float64)
        lo = np.asarray(self.origin)
        hi = lo + self.spacing * (np.asarray(self.values.shape[1:]) - 1)
        return np.all((xy >= lo) & (xy <= hi), axis=-1)


def window_nodes(xy_ref: np.ndarray, spacing: float, shape: tuple[int, int]) -> tuple[float, float]:
    """Origin (x, y) [m] of a (Nx, Ny) node window of ``spacing`` [m] centred on the
    bounding box of a reference path xy_ref (N, 2) [m], planning frame, snapped to
    multiples of ``spacing``. A path longer than the window is centred (check with
    :meth:`SdfGrid.covers`)."""
    xy_ref = np.asarray(xy_ref, dtype=np.float64)
    if xy_ref.ndim != 2 or xy_ref.shape[1] != 2 or xy_ref.shape[0] == 0:
        raise DataError(f"window_nodes: xy_ref shape {xy_ref.shape}, expected (N, 2)")
    if not np.all(np.isfinite(xy_ref)):
        raise DataError("window_nodes: xy_ref holds NaN or inf")
    if not (np.isfinite(spacing) and spacing > 0) or min(shape) < 2:
        raise DataError(
            f"window_nodes: need spacing > 0 and shape >= (2, 2), got {spacing}, {shape}"
        )
    center = 0.5 * (xy_ref.min(axis=0) + xy_ref.max(axis=0))
    half = 0.5 * spacing * (np.asarray(shape) - 1)
    origin = np.floor((center - half) / spacing + 0.5) * spacing
    return float(origin[0]), float(origin[1])


def sdf_grid(
    maps: CostMaps,
    times: np.ndarray,
    origin: tuple[float, float],
    spacing: float,
    shape: tuple[int, int],
) -> SdfGrid:
    """Sample ``maps`` (bilinear, time rule applied, +sdf_clip outside the maps) at
    times (M,) [s] on the (Nx, Ny) node window at ``origin`` [m] with ``spacing`` [m].

    Choose ``spacing`` >= the map resolution: a spline on a coarser grid smooths the
    cell-scale steps of the rasterised SDF, which keeps IPOPT's Hessian tame.
    """
    times = _as_array(times, "sdf_grid: times", np.float64, ndim=1)
    nx, ny = (int(n) for n in shape)
    if min(nx, ny) < 2 or not (np.isfinite(spacing) and spacing > 0):
        raise DataError(f"sdf_grid: need shape >= (2, 2) and spacing > 0, got {shape}, {spacing}")
    gx = origin[0] + spacing * np.arange(nx)
    gy = origin[1] + spacing * np.arange(ny)
    xy = np.stack(np.meshgrid(gx, gy, indexing="ij"), axis=-1).reshape(-1, 2)  # (Nx * Ny, 2)
    m = times.shape[0]
    t = np.repeat(times, xy.shape[0])
    values, _ = maps.lookup(t, np.tile(xy, (m, 1)))
    return SdfGrid(times=times, origin=origin, spacing=float(spacing),
                   values=values.reshape(m, nx, ny))  # fmt: skip
