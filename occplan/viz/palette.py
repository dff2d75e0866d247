"""The Occ3D-nuScenes class palette used by every occplan picture.

RGB values are the ones the public OccWorld visualiser (``visualize_demo.py``,
github wzzheng/OccWorld) uses for classes 1..16, which follow the common
Occ3D / SurroundOcc colour conventions. That visualiser never draws class 0
(``others``) or 17 (``free``); occplan adds black for ``others`` (as several Occ3D
tools colour it) and white for ``free``, so the palette covers all
18 class ids in ``occplan.constants.CLASS_NAMES`` order.

BEV pictures draw ``free`` as white: an empty column reads as background.
"""

from __future__ import annotations

import numpy as np
from matplotlib.colors import BoundaryNorm, ListedColormap

from occplan.constants import CLASS_NAMES, FREE, NUM_CLASSES

# (name, (R, G, B)) in class-id order; names equal occplan.constants.CLASS_NAMES.
_PALETTE: tuple[tuple[str, tuple[int, int, int]], ...] = (
    ("others", (0, 0, 0)),  # black
    ("barrier", (255, 120, 50)),  # orange
    ("bicycle", (255, 192, 203)),  # pink
    ("bus", (255, 255, 0)),  # yellow
    ("car", (0, 150, 245)),  # blue
    ("construction_vehicle", (0, 255, 255)),  # cyan
    ("motorcycle", (255, 127, 0)),  # dark orange
    ("pedestrian", (255, 0, 0)),  # red
    ("traffic_cone", (255, 240, 150)),  # light yellow
    ("trailer", (135, 60, 0)),  # brown
    ("truck", (160, 32, 240)),  # purple
    ("driveable_surface", (255, 0, 255)),  # magenta
    ("other_flat", (139, 137, 137)),  # grey
    ("sidewalk", (75, 0, 75)),  # dark purple
    ("terrain", (150, 240, 80)),  # light green
    ("manmade", (230, 230, 250)),  # lavender
    ("vegetation", (0, 175, 0)),  # green
    ("free", (255, 255, 255)),  # white (background)
)

PALETTE_NAMES: tuple[str, ...] = tuple(name for name, _ in _PALETTE)
# (18, 3) uint8 RGB, row c = colour of class id c.
OCC3D_PALETTE_RGB: np.ndarray = np.array([rgb for _, rgb in _PALETTE], dtype=np.uint8)
OCC3D_PALETTE_RGB.setflags(write=False)
# class name -> (R, G, B) uint8 triple.
CLASS_COLORS: dict[str, tuple[int, int, int]] = dict(_PALETTE)

if PALETTE_NAMES != CLASS_NAMES or len(_PALETTE) != NUM_CLASSES:  # pragma: no cover
    raise ImportError("occplan.viz.palette is out of step with occplan.constants.CLASS_NAMES")


def class_rgb01(class_id: int) -> tuple[float, float, float]:
    """Colour of one class id as floats in [0, 1] (what matplotlib takes)."""
    if not 0 <= int(class_id) < NUM_CLASSES:
        raise ValueError(f"class id {class_id} outside 0..{NUM_CLASSES - 1}")
    r, g, b = (int(v) for v in OCC3D_PALETTE_RGB[int(class_id)])
    return (r / 255.0, g / 255.0, b / 255.0)


def class_colormap() -> tuple[ListedColormap, BoundaryNorm]:
    """A (colormap, norm) pair mapping integer class ids 0..17 to the palette."""
    cmap = ListedColormap(OCC3D_PALETTE_RGB / 255.0, name="occ3d")
    norm = BoundaryNorm(np.arange(NUM_CLASSES + 1) - 0.5, NUM_CLASSES)
    return cmap, norm


def colorize(labels: np.ndarray, lighten: float = 0.0) -> np.ndarray:
    """Class-id image (...) -> RGB float image (..., 3) in [0, 1].

    ``lighten`` in [0, 1] blends every non-free colour toward white by that
    share (0 = the palette as is), which keeps drawn trajectories readable.
    """
    labels = np.asarray(labels)
    if not np.issubdtype(labels.dtype, np.integer):
        raise ValueError(f"class ids must be integers, got dtype {labels.dtype}")
    if labels.size and (labels.min() < 0 or labels.max() >= NUM_CLASSES):
        raise ValueError(f"class ids must lie in 0..{NUM_CLASSES - 1}")
    if not 0.0 <= lighten <= 1.0:
        raise ValueError(f"lighten must lie in [0, 1], got {lighten}")
    rgb = OCC3D_PALETTE_RGB[labels].astype(np.float64) / 255.0
    if lighten:
        rgb = rgb + (1.0 - rgb) * lighten
        rgb[labels == FREE] = 1.0
    return rgb
