"""Rasterise a simulated scene into Occ3D frames: semantics + visibility masks.

Static scenery is rasterised once per scene into a world-frame map (0.4 m
cells): a ground class per cell (terrain, other_flat, sidewalk, driveable
surface) and an optional static object (building, tree, hedge, pole, street
furniture) with its lowest and highest occupied layer. Each frame samples that
map at the ego grid's column centres (nearest cell) and paints the agent
boxes on top, all vectorised.

Heights (layer k covers z in [-1 + 0.4 k, -0.6 + 0.4 k] m, ego frame):
ground classes fill layers 1-2 (surface at z = 0.2 m); vehicles, pedestrians,
cones and barriers fill layers 3 .. (layer of their height); buildings layers
1 .. 8-15; trees a canopy from layer 5-7 to 9-14 over a trunk; hedges 3-4.

Visibility model (documented in docs/data.md):
* a voxel is visible from a sensor if its column's range r from the sensor is
  at most the nearest occluder range (+ one voxel) in its azimuth bin (2 deg)
  over the layers between the voxel's layer and the sensor's layer; occluders
  are voxels of non-ground classes (layers >= 3);
* voxels below the ground surface (layers 0-1) and the ego's own body are never
  visible;
* ``mask_lidar``: sensor at LIDAR_TOP (0.94, 0, 1.84) m, lowest beam at
  -30.67 deg (the nuScenes 32-beam lidar), so the ground within about 3 m of the
  sensor is unseen; no upper limit (Occ3D accumulates sweeps over time, which
  fills the region above the top beam);
* ``mask_camera``: a camera rig at (1.0, 0, 1.6) m, lowest ray at -60 deg,
  full 360 deg azimuth (the six nuScenes cameras overlap).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely

from occplan.constants import (
    DRIVEABLE_SURFACE,
    FREE,
    GRID_MIN,
    GRID_SHAPE,
    LIDAR2EGO_TRANSLATION,
    OTHER_FLAT,
    SIDEWALK,
    TERRAIN,
    VOXEL_SIZE,
)
from occplan.data.synthetic.world import SceneLayout
from occplan.geometry import voxel_centers

GROUND_LAYERS = (1, 2)  # layers filled by ground classes
OBJECT_BOTTOM = 3  # lowest layer of agents standing on the ground
MAP_RES = VOXEL_SIZE  # [m] cell size of the static world map
MAP_MARGIN = 62.0  # [m] map extent around the ego path (> grid half-diagonal 56.6 m)
AZIMUTH_BINS = 180
NO_OBJECT = FREE
EGO_BODY_X = (-1.0, 3.6)  # [m] ego frame x range of the ego body (never visible)
EGO_BODY_Y = 1.0  # [m] |y| bound of the ego body
LIDAR_ORIGIN = (LIDAR2EGO_TRANSLATION[0], 0.0, LIDAR2EGO_TRANSLATION[2])  # [m] ego frame
LIDAR_ELEVATION = (np.deg2rad(-30.67), np.pi / 2)  # [rad] lowest beam; no upper limit
CAMERA_ORIGIN = (1.0, 0.0, 1.6)  # [m] ego frame
CAMERA_ELEVATION = (np.deg2rad(-60.0), np.pi / 2)  # [rad]
NUM_LAYERS = GRID_SHAPE[2]


@dataclass
class StaticMap:
    """World-frame raster of the static scenery (cells (Mx, My) of MAP_RES metres)."""

    x0: float  # [m] world x of the lower corner
    y0: float
    ground: np.ndarray  # uint8 (Mx, My) ground class
    obj_cls: np.ndarray  # uint8 (Mx, My) static object class, NO_OBJECT where none
    obj_bottom: np.ndarray  # uint8 (Mx, My) lowest occupied layer
    obj_top: np.ndarray  # uint8 (Mx, My) highest occupied layer


def build_static_map(sc: SceneLayout, ego_xy: np.ndarray,
                     cover: np.ndarray | None = None) -> StaticMap:  # fmt: skip
    """Rasterise ``sc``'s ground areas and static objects around the ego path ``ego_xy`` (F, 2).

    cover: (P, 2) [m] more world points the map must reach (MAP_MARGIN around them too),
    e.g. wherever a simulated ego may drive; the map then grows by whole cells, so the
    cells of the ``ego_xy`` map stay where they are (the same frames render the same).
    """
    lo = ego_xy.min(axis=0) - MAP_MARGIN
    hi = ego_xy.max(axis=0) + MAP_MARGIN
    if cover is not None and len(cover):
        grow_lo = np.ceil(np.maximum(0.0, lo - (cover.min(axis=0) - MAP_MARGIN)) / MAP_RES)
        lo = lo - grow_lo * MAP_RES
        hi = np.maximum(hi, cover.max(axis=0) + MAP_MARGIN)
    shape = tuple(np.ceil((hi - lo) / MAP_RES).astype(int))
    xs = lo[0] + MAP_RES * (np.arange(shape[0]) + 0.5)
    ys = lo[1] + MAP_RES * (np.arange(shape[1]) + 0.5)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    ground = np.full(shape, TERRAIN, dtype=np.uint8)
    for geom, cls in (
        (sc.other_flat, OTHER_FLAT),
        (sc.sidewalk, SIDEWALK),
        (sc.drivable, DRIVEABLE_SURFACE),
    ):
        if geom.is_empty:
            continue
        shapely.prepare(geom)
        ground[shapely.contains_xy(geom, gx, gy)] = cls
    obj_cls = np.full(shape, NO_OBJECT, dtype=np.uint8)
    obj_bottom = np.zeros(shape, dtype=np.uint8)
    obj_top = np.zeros(shape, dtype=np.uint8)
    for b in sc.statics:
        half = 0.5 * np.hypot(b.length, b.width) + MAP_RES
        i0, i1 = np.clip(
            np.floor((np.array([b.cx - half, b.cx + half]) - lo[0]) / MAP_RES), 0, shape[0]
        )
        j0, j1 = np.clip(
            np.floor((np.array([b.cy - half, b.cy + half]) - lo[1]) / MAP_RES), 0, shape[1]
        )
        i0, j0 = int(i0), int(j0)
        i1, j1 = min(int(i1) + 1, shape[0]), min(int(j1) + 1, shape[1])
        if i1 <= i0 or j1 <= j0:
            continue
        px = gx[i0:i1, j0:j1] - b.cx
        py = gy[i0:i1, j0:j1] - b.cy
        if b.disc:
            r2 = px**2 + py**2
            inside = r2 <= (b.length / 2) ** 2
            trunk = r2 <= 0.45**2
        else:
            c, s = np.cos(b.yaw), np.sin(b.yaw)
            u, v = c * px + s * py, -s * px + c * py
            inside = (np.abs(u) <= b.length / 2) & (np.abs(v) <= b.width / 2)
            trunk = np.zeros_like(inside)
            if not inside.any():  # thin objects (poles): keep the centre cell
                inside[np.unravel_index(np.argmin(px**2 + py**2), px.shape)] = True
        obj_cls[i0:i1, j0:j1][inside] = b.cls
        obj_bottom[i0:i1, j0:j1][inside] = b.bottom
        obj_top[i0:i1, j0:j1][inside] = b.top
        if b.disc:
            obj_bottom[i0:i1, j0:j1][trunk] = OBJECT_BOTTOM
    return StaticMap(float(lo[0]), float(lo[1]), ground, obj_cls, obj_bottom, obj_top)


def paint_boxes(sem: np.ndarray, boxes_ego: np.ndarray, box_cls: np.ndarray, cx: np.ndarray,
                cy: np.ndarray) -> np.ndarray:  # fmt: skip
    """Paint agent boxes into semantics ``sem`` (X, Y, Z) in place; instance ids (X, Y).

    boxes_ego: (A, 6) box centre x, y, yaw, length, width, height in the grid's ego frame
    [m, rad]; box_cls: (A,) class id; cx, cy: (X,), (Y,) [m] column centres. A box fills
    layers OBJECT_BOTTOM .. its height; a box smaller than a cell keeps its centre cell.
    """
    inst = np.full(GRID_SHAPE[:2], -1, dtype=np.int32)
    x0, y0 = GRID_MIN[0], GRID_MIN[1]
    for a, (bx, by, byaw, bl, bw, bh) in enumerate(boxes_ego):
        half = 0.5 * np.hypot(bl, bw)
        i0 = max(0, int(np.floor((bx - half - x0) / VOXEL_SIZE)))
        i1 = min(GRID_SHAPE[0], int(np.floor((bx + half - x0) / VOXEL_SIZE)) + 1)
        j0 = max(0, int(np.floor((by - half - y0) / VOXEL_SIZE)))
        j1 = min(GRID_SHAPE[1], int(np.floor((by + half - y0) / VOXEL_SIZE)) + 1)
        if i1 <= i0 or j1 <= j0:
            continue
        px = cx[i0:i1, None] - bx
        py = cy[None, j0:j1] - by
        c, s = np.cos(byaw), np.sin(byaw)
        u, v = c * px + s * py, -s * px + c * py
        inside = (np.abs(u) <= bl / 2) & (np.abs(v) <= bw / 2)
        if not inside.any():
            ci = int(np.floor((bx - x0) / VOXEL_SIZE)) - i0
            cj = int(np.floor((by - y0) / VOXEL_SIZE)) - j0
            if 0 <= ci < i1 - i0 and 0 <= cj < j1 - j0:
                inside[ci, cj] = True
            else:
                continue
        k_top = int(
            np.clip(
                np.floor((bh - GRID_MIN[2]) / VOXEL_SIZE - 0.5), OBJECT_BOTTOM, NUM_LAYERS - 1
            )
        )
        block = sem[i0:i1, j0:j1, OBJECT_BOTTOM : k_top + 1]
        block[inside] = box_cls[a]
        inst[i0:i1, j0:j1][inside] = a
    return inst


class FrameRenderer:
    """Renders ego-frame Occ3D frames of one scene; grids and sensor geometry built once."""

    def __init__(self, smap: StaticMap, beyond_map: str = "raise") -> None:
        """beyond_map: what a grid column outside the static map holds: "raise" (the
        generator: its map covers every frame, so that is a bug) or "terrain" (a simulated
        ego may drive anywhere; the world beyond the scenery is bare terrain)."""
        if beyond_map not in ("raise", "terrain"):
            raise ValueError(f"beyond_map must be 'raise' or 'terrain', got {beyond_map!r}")
        self.smap = smap
        self.beyond_map = beyond_map
        self.cx = voxel_centers(0)  # (X,) [m] ego x of column centres
        self.cy = voxel_centers(1)  # (Y,)
        self.cz = voxel_centers(2)  # (Z,)
        ex, ey = np.meshgrid(self.cx, self.cy, indexing="ij")
        self.ex, self.ey = ex, ey
        self.layers = np.arange(NUM_LAYERS)
        body = (ex >= EGO_BODY_X[0]) & (ex <= EGO_BODY_X[1]) & (np.abs(ey) <= EGO_BODY_Y)
        self.sensors = [
            self._sensor(LIDAR_ORIGIN, LIDAR_ELEVATION, body),
            self._sensor(CAMERA_ORIGIN, CAMERA_ELEVATION, body),
        ]

    def _sensor(self, origin, elevation, body):
        dx, dy = self.ex - origin[0], self.ey - origin[1]
        rng = np.hypot(dx, dy)
        az = np.arctan2(dy, dx)
        bins = ((az + np.pi) / (2 * np.pi) * AZIMUTH_BINS).astype(np.int64) % AZIMUTH_BINS
        elev = np.arctan2(self.cz[None, None, :] - origin[2], rng[..., None])
        fov = (elev >= elevation[0]) & (elev <= elevation[1])
        fov &= ~body[..., None]
        fov[..., : GROUND_LAYERS[-1]] = False  # below the ground surface
        k_sensor = int(np.clip(np.floor((origin[2] - GRID_MIN[2]) / VOXEL_SIZE), 0, NUM_LAYERS - 1))
        return rng, bins, fov, k_sensor

    def static_columns(self, ego_x: float, ego_y: float, ego_yaw: float):
        """Map cells under the ego grid's columns: ground, object class, bottom, top (X, Y)."""
        c, s = np.cos(ego_yaw), np.sin(ego_yaw)
        wx = ego_x + c * self.ex - s * self.ey
        wy = ego_y + s * self.ex + c * self.ey
        m = self.smap
        i = np.floor((wx - m.x0) / MAP_RES).astype(np.int64)
        j = np.floor((wy - m.y0) / MAP_RES).astype(np.int64)
        inside = (i >= 0) & (j >= 0) & (i < m.ground.shape[0]) & (j < m.ground.shape[1])
        if inside.all():
            return m.ground[i, j], m.obj_cls[i, j], m.obj_bottom[i, j], m.obj_top[i, j]
        if self.beyond_map == "raise":
            raise ValueError("ego grid extends beyond the static map")
        i, j = np.where(inside, i, 0), np.where(inside, j, 0)
        return (np.where(inside, m.ground[i, j], TERRAIN).astype(np.uint8),
                np.where(inside, m.obj_cls[i, j], NO_OBJECT).astype(np.uint8),
                np.where(inside, m.obj_bottom[i, j], 0).astype(np.uint8),
                np.where(inside, m.obj_top[i, j], 0).astype(np.uint8))  # fmt: skip

    def render(
        self, ego_pose: tuple[float, float, float], boxes_ego: np.ndarray, box_cls: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Semantics uint8 (X, Y, Z) and instance ids int32 (X, Y) (-1: none) of one frame.

        ego_pose: world (x, y, yaw) of the ego origin [m, rad]. boxes_ego: (A, 6) agent
        box centre x, y, yaw, length, width, height in THIS ego frame [m, rad].
        """
        ground, ocls, obot, otop = self.static_columns(*ego_pose)
        k = self.layers[None, None, :]
        sem = np.full(GRID_SHAPE, FREE, dtype=np.uint8)
        sem[:, :, GROUND_LAYERS[0] : GROUND_LAYERS[-1] + 1] = ground[..., None]
        has = ocls != NO_OBJECT
        obj = has[..., None] & (k >= obot[..., None]) & (k <= otop[..., None])
        sem = np.where(obj, ocls[..., None], sem)
        inst = paint_boxes(sem, boxes_ego, box_cls, self.cx, self.cy)
        return sem, inst

    def visibility(self, sem: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(mask_lidar, mask_camera), uint8 (X, Y, Z) 0/1, of semantics ``sem``.

        Each occluding column (non-ground voxels in layers >= 3) is reduced to its
        layer interval [b, t]; it blocks a voxel of layer k behind it in the same
        azimuth bin when [b, t] meets the layers between k and the sensor's layer.
        """
        occ = sem[:, :, OBJECT_BOTTOM:] != FREE  # (X, Y, Z')
        col = occ.any(axis=-1)
        ci, cj = np.nonzero(col)
        occ_c = occ[ci, cj]  # (C, Z')
        b = np.argmax(occ_c, axis=1) + OBJECT_BOTTOM
        t = NUM_LAYERS - 1 - np.argmax(occ_c[:, ::-1], axis=1)
        masks = []
        for rng, bins, fov, ks in self.sensors:
            r, bb = rng[ci, cj], bins[ci, cj]
            # voxels at or below the sensor layer: blocked by columns with b <= ks and t >= k
            low = np.full(AZIMUTH_BINS * NUM_LAYERS, np.inf)
            sel = b <= ks
            np.minimum.at(low, bb[sel] * NUM_LAYERS + t[sel], r[sel])
            low = np.minimum.accumulate(low.reshape(AZIMUTH_BINS, NUM_LAYERS)[:, ::-1], axis=1)[
                :, ::-1
            ]
            # voxels at or above the sensor layer: blocked by columns with t >= ks and b <= k
            high = np.full(AZIMUTH_BINS * NUM_LAYERS, np.inf)
            sel = t >= ks
            np.minimum.at(high, bb[sel] * NUM_LAYERS + b[sel], r[sel])
            high = np.minimum.accumulate(high.reshape(AZIMUTH_BINS, NUM_LAYERS), axis=1)
            block = np.where(self.layers[None, :] <= ks, low, high)
            vis = rng[..., None] <= block[bins] + VOXEL_SIZE
            masks.append((vis & fov).astype(np.uint8))
        return masks[0], masks[1]
