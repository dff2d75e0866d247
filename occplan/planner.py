"""The planning API: world model -> cost maps -> MPC, one call.

>>> planner = Planner.from_pretrained("occworld-tiny-synth", controller="osqp")
>>> result = planner.plan(history_occ, history_disp, command=None)
>>> result.optimized_lidar      # (6, 2) the refined plan, lidar-origin waypoints

Frames (``docs/data.md``): occupancy is in each frame's own EGO
frame (x forward, y left); trajectories in and out of the planner are
lidar-origin waypoints in the current LIDAR frame (x right, y forward), 6 steps
at 0.5 s, cumulative, as the info pickle and the published metrics use them.
The world model's per-step displacements become waypoints by
``PlannerConfig.trajectory_rule`` (:func:`occplan.geometry.chain_displacements`):
``"arc"`` (default) turns each step by the heading change its displacement implies,
``"sum"`` is the reference's plain cumulative sum (straight at any curvature; the
``occworld`` evaluation protocol uses it, for parity).
The MPC works on rear-axle poses in the current ego frame; the conversions live
in :mod:`controllers.reference`.

Occupancy source for the cost maps (``occupancy=``):

* ``"forecast"``: the world model's forecast; frame k is placed in the planning
  frame with the pose of step k of the selected learned plan;
* ``"gt"``: the oracle future (evaluation only): GT occupancy and GT poses;
* ``"copy"``: the current frame repeated (static-world baseline), identity poses.

Mode choice without a command (documented rule): each of the three decoded
modes is scored on the cost maps of the chosen source: for every step k and
footprint disc, ``max(0, margin - sdf)`` (clearance shortfall, metres) plus
``offroad_weight * max(0, offroad_dist)`` of the disc centres, summed over the
horizon; the lowest score wins, ties going to the mode of the default command
(straight). With a command, its mode is used (the published behaviour).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from controllers import MPCConfig, MPCResult, build_controller
from controllers.reference import (
    estimate_initial_state,
    lidar_waypoints_to_rear_axle,
    rear_axle_to_lidar_waypoints,
)
from controllers.vehicle import VehicleLimits, footprint_discs
from occplan.constants import (
    CMD_STRAIGHT,
    EGO_WIDTH,
    FREE,
    GRID_SHAPE,
    KEYFRAME_DT,
    NUM_FUTURE,
    NUM_HISTORY,
)
from occplan.costmap import CostMapConfig, CostMaps, build_costmaps, padded_bev_codes, warp_bev
from occplan.costmap.build import height_band, padded_mask_codes
from occplan.costmap.calibration import CalibrationMap, load_calibration
from occplan.costmap.gating import ForecastGateConfig, reachable_mask
from occplan.costmap.risk import build_risk_costmaps, sample_masks
from occplan.costmap.road import RoadConfig, with_road
from occplan.dynamic_carry import (
    DynamicCarryConfig,
    carried_only,
    carry_dynamic_objects,
    observed_objects,
    vacated_columns,
)
from occplan.errors import ConfigError, DataError, UsageError
from occplan.geometry import TRAJECTORY_RULES, chain_displacements, lidar2ego_matrix, se2
from occplan.proposals import REFERENCE_RULES, CandidateConfig, choose_reference
from occplan.static_world import StaticWorldConfig, carry_static_world
from occplan.validate import class_ids, float_array, polyline
from worldmodel import Forecaster, SamplingConfig, load_checkpoint
from worldmodel.checkpoint import resolve_checkpoint

OccupancySource = Literal["forecast", "gt", "copy"]
OCCUPANCY_SOURCES: tuple[str, ...] = ("forecast", "gt", "copy")
CONTROLLERS: tuple[str, ...] = ("none", "osqp", "casadi")
LEARNED = "none"
"""Key of the learned plan (no MPC) in :meth:`Planner.plan_sources`' results."""

FORECAST_DECODES: tuple[str, ...] = ("band", "full")
"""``PlannerConfig.forecast_decode`` values."""

PLANNER_YAML = Path(__file__).parent / "configs" / "planner.yaml"
"""The planner's defaults (PlannerConfig and the MPC's), shipped in the package; the
repository's ``configs/planner.yaml`` is this file."""


@functools.lru_cache(maxsize=1)
def _planner_yaml() -> dict:
    from occplan.config import load_yaml

    data = load_yaml(PLANNER_YAML)
    if set(data) != {"planner", "mpc"}:
        raise ConfigError(f"{PLANNER_YAML}: expected the sections 'planner' and 'mpc', got "
                          f"{sorted(data)}")  # fmt: skip
    return data


def load_planner_config(path: str | Path | None = None) -> tuple[PlannerConfig, MPCConfig]:
    """(PlannerConfig, MPCConfig) from a planner YAML (sections ``planner`` and ``mpc``;
    None: the shipped defaults, :data:`PLANNER_YAML`). Keys a file leaves out of ``mpc``
    keep :class:`controllers.MPCConfig`'s; ``planner`` must be complete."""
    from occplan.config import from_dict, load_yaml

    data = _planner_yaml() if path is None else load_yaml(path)
    where = str(PLANNER_YAML if path is None else path)
    missing = {"planner", "mpc"} - set(data)
    if missing:
        raise ConfigError(f"{where}: missing section(s) {sorted(missing)}")
    return (from_dict(PlannerConfig, data["planner"], f"{where}:planner"),
            from_dict(MPCConfig, data["mpc"], f"{where}:mpc"))  # fmt: skip


def default_planner_config() -> PlannerConfig:
    """The planner's default :class:`PlannerConfig` (``configs/planner.yaml``)."""
    return load_planner_config()[0]


def default_mpc_config() -> MPCConfig:
    """The MPC configuration the planner uses by default (``configs/planner.yaml``):
    :class:`controllers.MPCConfig` with vehicle limits tightened so that plans judged from
    their 0.5 s waypoints stay within the vehicle's, one BEV cell of hard clearance, a stiff
    lateral weight, more solver iterations and the published metric's box kept clear."""
    return load_planner_config()[1]


@dataclass(frozen=True)
class SampledPlanningConfig:
    """Plan the ``forecast`` source on K sampled futures instead of the argmax rollout
    (:mod:`occplan.costmap.risk`: a hard clearance constraint on the cells at least
    ``threshold`` of the samples occupy, the expected soft-clearance penalty of the
    samples for the rest). Sample 0 is the argmax rollout, so the learned plan and the
    MPC reference stay the argmax forecast's."""

    enabled: bool = False
    """False: the argmax forecast alone (the published path); True: sampled futures."""
    num_samples: int = 4
    """K >= 1 futures (sample 0 the argmax; K = 1 plans on the argmax forecast through
    the risk-aware maps, which then equal the argmax maps)."""
    temperature: float = 1.0
    """>= 0: code-logit temperature of samples 1 .. K-1 (0: all argmax)."""
    top_k: int | None = None
    """None or >= 1: draw only among the top_k codes of each latent position."""
    seed: int = 0
    """>= 0: the samples' seed (the same seed, the same samples)."""
    threshold: float = 0.5
    """(0, 1]: occupancy probability from which a cell is a hard obstacle."""
    calibration: str | None = None
    """The occupancy probability: None, the share of the samples; a calibration file
    (:mod:`occplan.costmap.calibration`, ``occplan calibrate``) or ``"shipped"`` (the
    shipped checkpoint's), the calibrated probability of that file's map for K. A file
    belongs to the checkpoint it was fitted with."""

    def __post_init__(self):
        if not isinstance(self.enabled, bool):
            raise ConfigError(f"SampledPlanningConfig.enabled: expected a bool, got "
                              f"{self.enabled!r}")  # fmt: skip
        t = self.threshold
        if isinstance(t, bool) or not isinstance(t, (int, float)) or not 0 < t <= 1:
            raise ConfigError(f"SampledPlanningConfig.threshold: expected a number in (0, 1], "
                              f"got {t!r}")  # fmt: skip
        self.sampling()  # validates num_samples, temperature, top_k, seed
        if self.calibration is not None and (not isinstance(self.calibration, str)
                                             or not self.calibration):
            raise ConfigError(f"SampledPlanningConfig.calibration: expected null, 'shipped' or "
                              f"a file path, got {self.calibration!r}")  # fmt: skip

    def sampling(self) -> SamplingConfig:
        """The world model's :class:`worldmodel.SamplingConfig` (sample 0 the argmax)."""
        return SamplingConfig(num_samples=self.num_samples, temperature=self.temperature,
                              top_k=self.top_k, seed=self.seed, include_argmax=True)


@dataclass(frozen=True)
class PlannerConfig:
    """How the planner turns a forecast into a plan. No defaults of its own: the planner's
    are ``configs/planner.yaml`` (:func:`default_planner_config`); vary them with
    ``dataclasses.replace(default_planner_config(), ...)``."""

    costmap: CostMapConfig
    """Cost-map construction (class grouping, grid, time rule, SDF clip: the clip must
    clear the MPC's clearance radii, which the MPC checks)."""
    forecast_gate: ForecastGateConfig
    """Drop forecast obstacles that no object observed in the last two history frames
    could reach (:mod:`occplan.costmap.gating`; the ``forecast`` source only)."""
    static_world: StaticWorldConfig
    """Carry the current frame's static classes into the forecast, moved by the world
    model's plan (:mod:`occplan.static_world`)."""
    mode_margin: float
    """[m] clearance below which a disc is penalised when modes are scored by cost."""
    mode_offroad_weight: float
    """[1] weight of the off-road distance of the disc centres in the mode score."""
    trajectory_rule: str
    """How the world model's per-step displacements chain into waypoints: "arc" (each
    displacement is the one into its frame, in that frame: the clean protocol) or "sum"
    (the reference's cumulative sum, for the occworld protocol's parity)."""
    forecast_decode: str
    """Which voxels of the forecast the tokenizer decodes: "band" (the planning decode:
    only the height layers of the cost maps' band, :func:`planning_layers`, the others
    FREE; the cost maps, hence the plans, are those of the full decode) or "full" (every
    layer, for a caller that shows or scores ``PlanResult.forecast_occ``)."""
    reference: str
    """What the MPC refines: "learned" (the selected learned plan) or "candidates" (the
    best of the learned modes, constant velocity and IDM speed profiles / lateral offsets
    along the learned and constant-velocity paths, scored on the cost maps in the manner
    of PDM-Closed: :func:`occplan.proposals.choose_reference`, docs/mpc.md)."""
    candidates: CandidateConfig
    """The candidate set and its switching margin (``reference: candidates``)."""
    sampling: SampledPlanningConfig = SampledPlanningConfig()
    """Argmax (``enabled: false``) or sampled-future planning of the ``forecast`` source."""
    road: RoadConfig = RoadConfig()
    """The road the off-road distance of every source's cost maps measures
    (:mod:`occplan.costmap.road`: the observed frame's road, eroded by a margin)."""
    gt_x_range: tuple[float, float] | None = None
    """[m] planning-frame x extent of the ``gt`` source's cost maps (None: ``costmap.x_range``,
    as every other source). The GT future frames are real, so maps that reach past the
    current frame's grid (120 m: what 40 m/s covers in 3 s) show the oracle what lies ahead
    of where the ego will be (docs/mpc.md, "Beyond the grid"); the forecast's far field is
    the world model's guess, and its own extent is ``forecast_x_range``."""
    gt_protocol_margin: float | None = None
    """[m] on the ``gt`` source the MPC's protocol box also covers itself shifted this much
    to the left (``MPCConfig.protocol_margin`` of a copy of each controller; None: the
    controller's own). The published metric tests its box as 0.5 m raster cells up to
    0.58 m left of it against an agent raster reaching past the agent, which exact GT
    occupancy does not show; on a forecast, whose own errors are larger, a wider box cost
    more than it saved on the tuning splits (docs/mpc.md, "Protocol box")."""
    forecast_x_range: tuple[float, float] | None = None
    """[m] planning-frame x extent of the ``forecast`` source's cost maps (None:
    ``costmap.x_range``). Past the observed +-40 m the forecast frames alone fill them,
    the world model's guess; with ``dynamic_carry.beyond_view: carried`` only the moving
    objects the ego observed are kept there (docs/costmap.md, "Dynamic carry")."""
    dynamic_carry: DynamicCarryConfig = DynamicCarryConfig()
    """Carry the moving objects of the last two history frames into the forecast at their
    observed velocity, placed by the world model's plan (:mod:`occplan.dynamic_carry`);
    the carried cells pass the forecast gate."""

    def costmap_for(self, source: str) -> CostMapConfig:
        """The cost-map configuration of occupancy ``source``: ``costmap``, with
        ``gt_x_range`` for ``gt`` and ``forecast_x_range`` for ``forecast`` where set."""
        if source == "gt" and self.gt_x_range is not None:
            return dataclasses.replace(self.costmap, x_range=self.gt_x_range)
        if source == "forecast" and self.forecast_x_range is not None:
            return dataclasses.replace(self.costmap, x_range=self.forecast_x_range)
        return self.costmap

    def __post_init__(self):
        m = self.gt_protocol_margin
        if m is not None and (isinstance(m, bool) or not isinstance(m, (int, float))
                              or not 0 <= m < EGO_WIDTH / 2):  # fmt: skip
            raise ConfigError(f"PlannerConfig.gt_protocol_margin: expected null or a number in "
                              f"[0, {EGO_WIDTH / 2}) m, got {m!r}")  # fmt: skip
        if self.gt_x_range is not None:
            self.costmap_for("gt")  # CostMapConfig validates the range against its cells
        if self.forecast_x_range is not None:
            self.costmap_for("forecast")
        if self.trajectory_rule not in TRAJECTORY_RULES:
            raise ConfigError(f"PlannerConfig.trajectory_rule: {self.trajectory_rule!r} is not "
                              f"one of {TRAJECTORY_RULES}")
        if self.forecast_decode not in FORECAST_DECODES:
            raise ConfigError(f"PlannerConfig.forecast_decode: {self.forecast_decode!r} is not "
                              f"one of {FORECAST_DECODES}")
        if self.reference not in REFERENCE_RULES:
            raise ConfigError(f"PlannerConfig.reference: {self.reference!r} is not one of "
                              f"{REFERENCE_RULES}")  # fmt: skip


@dataclass(frozen=True)
class PlanResult:
    """Everything one ``plan()`` call produced. Trajectories: current lidar frame [m]."""

    learned_modes_lidar: np.ndarray | None
    """(3, 6, 2) the world model's plan of each command mode [right, left, straight]
    (None where the world model did not run: a given reference on ``gt`` / ``copy``)."""
    selected_mode: int | None
    """Index of the mode used as the learned plan and the MPC reference (None: given)."""
    mode_selection: str
    """'command' (given), 'cost' (scored on the cost maps, module docstring) or 'given'
    (``reference_lidar``: a plan from elsewhere)."""
    learned_lidar: np.ndarray
    """(6, 2) the selected learned plan (or the given reference)."""
    optimized_lidar: np.ndarray | None
    """(6, 2) the MPC plan (None without a controller)."""
    optimized_poses_ego: np.ndarray | None
    """(6, 3) rear-axle (x, y, yaw) of the MPC plan, current ego frame."""
    mpc: MPCResult | None
    """The controller's full result (status, states, controls, slack, fallback, timings)."""
    forecast_occ: np.ndarray | None
    """(6, X, Y, Z) uint8 forecast occupancy (each frame in its own ego frame); None when
    no source of the call was ``forecast`` (the world model then only gave the plans)."""
    costmaps: CostMaps
    """The cost maps the plan was optimised on (planning frame; 7 maps: the observed
    current frame at 0 s, then 0.5 .. 3.0 s)."""
    occupancy: str
    """Occupancy source of the cost maps."""
    timings: dict[str, float]
    """[s] per stage: forecast, costmaps, mode_selection, reference (choosing the MPC's
    reference among candidates), mpc, total."""
    status: str = "ok"
    """'ok', or 'unrepresentable_history' when the history is one the vehicle model
    cannot represent (reversing, beyond its speed range, a heading change beyond its
    steering): the plan is made all the same; ``warnings`` says what."""
    warnings: tuple[str, ...] = ()
    """One line per problem found in the inputs (empty when ``status`` is 'ok'), and
    :data:`BEYOND_GRID_WARNING` lines when the plan leaves the observed area."""
    reference: str | None = None
    """Which candidate the MPC refined (``PlannerConfig.reference: candidates``; names as
    :func:`occplan.proposals.choose_reference`), "learned" with the learned reference, None
    without an MPC."""
    beyond_grid: bool = False
    """The plan's ego box leaves the current frame's observed area (+-40 m): there the
    cost maps hold only the future frames' occupancy (GT or forecast, placed by their
    poses), and free, drivable space where none covers it (docs/mpc.md, "Beyond the
    grid")."""

    @property
    def plan_lidar(self) -> np.ndarray:
        """The plan to drive: the MPC's where there is one, else the learned plan."""
        return self.learned_lidar if self.optimized_lidar is None else self.optimized_lidar

    @property
    def fallback(self) -> str | None:
        return None if self.mpc is None else self.mpc.fallback


def planning_layers(config: CostMapConfig) -> tuple[int, int]:
    """[lo, hi) of the height layers the cost maps read (:func:`occplan.costmap.height_band`
    of the source grid): all the planning decode needs. The forecast's other voxels change
    neither mask (each column's masks test the band's voxels only) nor the static-world
    carry, which keeps or replaces each voxel on its own."""
    return height_band(GRID_SHAPE[2], config)


def poses_from_waypoints(traj_lidar: np.ndarray, lidar2ego: np.ndarray) -> np.ndarray:
    """(6, 4, 4) T_plan <- ego_k of the ego frames along a lidar-origin plan (6, 2)."""
    rear = lidar_waypoints_to_rear_axle(traj_lidar, lidar2ego)  # (6, 3)
    planar = se2(rear[:, 0], rear[:, 1], rear[:, 2])  # (6, 3, 3)
    poses = np.tile(np.eye(4), (len(rear), 1, 1))
    poses[:, :2, :2] = planar[:, :2, :2]
    poses[:, :2, 3] = planar[:, :2, 2]
    return poses


def previous_frame_pose(history_disp: np.ndarray, yaw_change: float | None,
                        lidar2ego: np.ndarray) -> np.ndarray:  # fmt: skip
    """(4, 4) T_ego_now <- ego_prev of the previous history frame, from the displacement into
    the current frame (history_disp[-1], current lidar frame [m]) and the heading change
    over that step ``yaw_change`` [rad] (None: 0, a straight step)."""
    yaw = 0.0 if yaw_change is None else float(yaw_change)
    if not np.isfinite(yaw):
        raise DataError(f"yaw_change must be finite, got {yaw_change}")
    c, s = np.cos(-yaw), np.sin(-yaw)
    lidar_prev = np.eye(4)  # T_lidar_now <- lidar_prev
    lidar_prev[:2, :2] = [[c, -s], [s, c]]
    lidar_prev[:2, 3] = -np.asarray(history_disp, dtype=np.float64)[-1]
    return lidar2ego @ lidar_prev @ np.linalg.inv(lidar2ego)


def constant_velocity_lidar(history_disp: np.ndarray, steps: int = NUM_FUTURE) -> np.ndarray:
    """Constant-velocity baseline (steps, 2): the displacement into the current frame repeated."""
    last = np.asarray(history_disp, dtype=np.float64)[-1]
    return last[None] * np.arange(1, steps + 1)[:, None]


def cap_plan_speed(traj_lidar: np.ndarray, max_speed: float, dt: float = KEYFRAME_DT
                   ) -> np.ndarray:  # fmt: skip
    """The plan (T, 2) [m] (lidar-origin waypoints from the origin at 0 s, lidar frame)
    retimed along its own path so that no step is faster than ``max_speed`` [m/s]: each
    step's arc length is cut to ``max_speed * dt`` and the waypoints are moved back along
    the path. The path's shape is unchanged; a plan within the limit is returned as is.

    Why: the world model's ego head continues the history's acceleration. Open-loop that
    is a small error; in closed loop the faster plan makes a faster history and the next
    plan is faster again (the learned row drove 1.4x the expert's distance, docs/sim.md),
    so a planner that knows the road's speed limit holds its plan to it.
    """
    traj = np.asarray(traj_lidar, dtype=np.float64)
    pts = np.concatenate([np.zeros((1, 2)), traj])
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    step = max_speed * dt
    if np.all(seg <= step + 1e-9):
        return traj
    s = np.concatenate([[0.0], np.cumsum(seg)])
    s_new = np.cumsum(np.minimum(seg, step))  # (T,) arc length of each retimed waypoint
    return np.stack([np.interp(s_new, s, pts[:, 0]), np.interp(s_new, s, pts[:, 1])], axis=1)


def _check_speed_limit(speed_limit: float | None) -> None:
    if speed_limit is not None and not (np.isfinite(speed_limit) and speed_limit > 0):
        raise DataError(f"speed_limit must be a positive number [m/s], got {speed_limit}")


HISTORY_REVERSE_TOLERANCE = 0.05
"""[m] backward motion of a history step (along the lidar frame's forward axis y) above
which the history counts as reversing: the vehicle model drives forward only."""
HISTORY_YAW_TOLERANCE = 0.1
"""[rad] heading change allowed beyond what the vehicle's steering range explains over the
last step (pose noise while standing still)."""
STATUS_OK = "ok"
STATUS_UNREPRESENTABLE_HISTORY = "unrepresentable_history"
"""``PlanResult.status`` when the history is one the planner cannot represent (reversing,
faster than the vehicle's speed range, a heading change its steering cannot make): the
plan is still made (speed clamped, the turn clipped) and ``PlanResult.warnings`` says
what was wrong."""


STATUS_BEYOND_GRID = "beyond_grid"
"""``PlanResult.status`` when the history is fine but the plan leaves the observed area."""
BEYOND_GRID_WARNING = ("plan: the ego box leaves the current frame's observed area (+-40 m): "
                       "there the MPC saw only the future frames' occupancy and assumed free, "
                       "drivable space where none covers it")  # fmt: skip


def plan_beyond_grid(traj_lidar: np.ndarray, extent: tuple[float, float, float, float],
                     lidar2ego: np.ndarray | None = None,
                     limits: VehicleLimits | None = None) -> bool:  # fmt: skip
    """Whether the ego box of a plan (6, 2) [m] (lidar-origin waypoints, current lidar frame)
    reaches past ``extent`` (x_min, x_max, y_min, y_max) [m] of the planning (current ego)
    frame, e.g. ``CostMaps.extent``, at any waypoint: its front or rear edge, along the
    path's heading, beyond it (on a +-40 m grid: above about 12 m/s held for 3 s)."""
    limits = limits or VehicleLimits()
    rear = lidar_waypoints_to_rear_axle(check_plan(traj_lidar), lidar2ego)  # (6, 3) ego frame
    heading = np.stack([np.cos(rear[:, 2]), np.sin(rear[:, 2])], -1)
    ends = [rear[:, :2] + (limits.rear_axle_to_center + sign * limits.length / 2) * heading
            for sign in (-1.0, 1.0)]  # fmt: skip
    pts = np.concatenate(ends)
    x0, x1, y0, y1 = extent
    return bool(np.any((pts[:, 0] < x0) | (pts[:, 0] > x1) | (pts[:, 1] < y0)
                       | (pts[:, 1] > y1)))  # fmt: skip


def check_plan(traj_lidar: np.ndarray, what: str = "plan") -> np.ndarray:
    """A (6, 2) finite lidar-origin plan [m] as float64, or a DataError naming ``what``."""
    return float_array(what, traj_lidar, (NUM_FUTURE, 2))


def _check_history(history_occ, history_disp, command, history_command, yaw_change=None,
                   limits: VehicleLimits | None = None):
    """Validate plan()'s inputs; returns (occ uint8, disp float64, commands, warnings) where
    ``warnings`` names what of the history the vehicle model cannot represent."""
    occ = class_ids("history_occ", history_occ, (NUM_HISTORY, *GRID_SHAPE))
    disp = float_array("history_disp", history_disp, (NUM_HISTORY, 2))  # [m]
    if command is not None:
        command = float_array("command", command, finite=False, dtype=np.float32)
    if history_command is not None:
        history_command = float_array("history_command", history_command, finite=False,
                                      dtype=np.float32)  # fmt: skip
    if yaw_change is not None:
        if isinstance(yaw_change, (str, bytes)) or np.ndim(yaw_change) != 0:
            raise DataError(f"yaw_change: expected a number [rad], got {yaw_change!r}")
        yaw_change = float(yaw_change)
        if not np.isfinite(yaw_change):
            raise DataError(f"yaw_change must be finite, got {yaw_change}")
    limits = limits or VehicleLimits()
    warnings: list[str] = []
    back = -disp[:, 1]  # lidar frame: y forward
    if back.max() > HISTORY_REVERSE_TOLERANCE:
        k = int(np.argmax(back))
        warnings.append(f"history_disp: reversing ({back[k]:.2f} m backwards into history "
                        f"frame {k}); the vehicle model drives forward only")
    speed = np.hypot(disp[:, 0], disp[:, 1]) / KEYFRAME_DT
    if speed.max() > limits.max_speed:
        warnings.append(f"history_disp: speed {speed.max():.1f} m/s beyond the vehicle's "
                        f"{limits.max_speed:g} m/s (clamped)")
    if yaw_change is not None:
        arc = float(np.hypot(*disp[-1]))
        most = arc * np.tan(limits.max_steer) / limits.wheelbase + HISTORY_YAW_TOLERANCE
        if abs(yaw_change) > most:
            warnings.append(f"yaw_change: {yaw_change:.2f} rad over a {arc:.2f} m step needs "
                            f"more than the {limits.max_steer:g} rad steering range (at most "
                            f"{most:.2f} rad)")
    return occ, disp, history_commands(command, history_command), warnings


def history_commands(command: np.ndarray | None,
                     history_command: np.ndarray | None = None) -> np.ndarray | None:
    """The (5, 3) command input of the world model, or None when the command is withheld.

    command: (3,) one-hot [right, left, straight] of the current frame; history_command:
    (5, 3) commands of the history frames (default: ``command`` tiled); the current frame's
    row is always ``command``.
    """
    if command is None:
        return None
    cmd = np.asarray(command, dtype=np.float32)
    if cmd.shape != (3,) or not (np.isin(cmd, (0, 1)).all() and cmd.sum() == 1):
        raise DataError(f"command: expected a (3,) one-hot [right, left, straight], got {cmd}")
    if history_command is None:
        return np.tile(cmd, (NUM_HISTORY, 1))
    cmd_hist = np.array(history_command, dtype=np.float32)
    if cmd_hist.shape != (NUM_HISTORY, 3):
        raise DataError(f"history_command: expected (5, 3), got {cmd_hist.shape}")
    cmd_hist[-1] = cmd
    return cmd_hist


class Planner:
    """World model + cost-map builder + controller, with numpy in and out.

    forecaster: a :class:`worldmodel.Forecaster` (may be None when only the
    ``gt`` / ``copy`` occupancy sources are used, e.g. controller tests).
    controller: an MPC back end from :func:`controllers.build_controller`, or None
    for the raw learned plan.
    """

    def __init__(self, forecaster: Forecaster | None, controller=None,
                 config: PlannerConfig | None = None,
                 lidar2ego: np.ndarray | None = None):  # fmt: skip
        self.forecaster = forecaster
        self.controller = controller
        self.config = config or default_planner_config()
        self.limits = controller.config.limits if controller is not None else VehicleLimits()
        self.footprint = footprint_discs(self.limits)
        self.lidar2ego = lidar2ego_matrix() if lidar2ego is None else np.asarray(lidar2ego)
        self.calibration = self._calibration_map()
        self._gt_controllers: dict[int, tuple] = {}  # id -> (controller, its gt copy)

    def _calibration_map(self) -> CalibrationMap | None:
        """The sampled path's calibration map (``config.sampling.calibration``), loaded
        and checked against the sampling settings once, when sampling is on."""
        cfg = self.config.sampling
        if not cfg.enabled or cfg.calibration is None:
            return None
        return load_calibration(cfg.calibration).map_for(
            cfg.num_samples, cfg.temperature, cfg.top_k, self.config.costmap.resolution)

    # --- construction -----------------------------------------------------------------
    @classmethod
    def from_pretrained(cls, name_or_path: str | Path = "occworld-tiny-synth",
                        controller: str = "osqp", device: str | torch.device = "cpu",
                        mpc_config: MPCConfig | None = None,
                        config: PlannerConfig | None = None) -> Planner:  # fmt: skip
        """A planner from a shipped checkpoint name or a checkpoint path.

        controller: 'osqp', 'casadi' or 'none' (the raw learned plan).
        """
        path = resolve_checkpoint(name_or_path)
        model, _, _ = load_checkpoint(path, map_location=device)
        model.to(device)
        return cls(Forecaster(model), make_controller(controller, mpc_config), config)

    # --- planning ---------------------------------------------------------------------
    def forecast(self, history_occ: np.ndarray, history_disp: np.ndarray,
                 history_command: np.ndarray | None, yaw_change: float | None = None,
                 objects: list | None = None) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
        """Batch-of-one forecast: occupancy (6, X, Y, Z) uint8 (the decoded forecast with
        the static world carried in, unless ``config.static_world`` is off, and the observed
        moving objects, if ``config.dynamic_carry`` is on: ``yaw_change`` [rad] is the last
        history step's heading change, None: 0; ``objects`` as :meth:`carry_dynamic`'s) and
        mode plans (3, 6, 2), current lidar frame [m]."""
        layers = planning_layers(self.config.costmap) if self.config.forecast_decode == "band" \
            else None  # fmt: skip
        occ, modes, mode = self.decoded_forecast(history_occ, history_disp, history_command,
                                                 layers)  # fmt: skip
        occ = self.carry_static(occ, np.asarray(history_occ)[-1], modes[mode])
        return self.carry_dynamic(occ, history_occ, history_disp, yaw_change, modes[mode],
                                  objects), modes

    def decoded_forecast(self, history_occ: np.ndarray, history_disp: np.ndarray,
                         history_command: np.ndarray | None,
                         layers: tuple[int, int] | None = None, decode: bool = True
                         ) -> tuple[np.ndarray | None, np.ndarray, int]:  # fmt: skip
        """The world model's own forecast: decoded occupancy (6, X, Y, Z) uint8, mode plans
        (3, 6, 2) [m] and the mode its rollout fed back (the last history command's).
        ``layers`` (lo, hi): decode those height layers only (the others FREE,
        :meth:`worldmodel.Forecaster.decode_frames`); None: all. ``decode=False``: no
        occupancy (None; the decoder is over half the forecast's work), the same plans."""
        if self.forecaster is None:
            raise UsageError("occupancy='forecast' needs a world model: this Planner has none")
        dev = self.forecaster.device
        occ_t = torch.from_numpy(np.ascontiguousarray(history_occ))[None].to(dev)
        disp_t = torch.from_numpy(history_disp.astype(np.float32))[None].to(dev)
        cmd_t = None if history_command is None else torch.from_numpy(history_command)[None]
        out = self.forecaster.forecast(occ_t, disp_t, cmd_t, steps=NUM_FUTURE, layers=layers,
                                       decode=decode)  # fmt: skip
        occ = out.occ[0].cpu().numpy() if decode else None
        modes = out.disp_modes[0].permute(1, 0, 2).double().cpu().numpy()  # (3, 6, 2)
        return occ, chain_displacements(modes, self.config.trajectory_rule), int(out.mode[0])

    def learned_plan(self, history_occ: np.ndarray, history_disp: np.ndarray,
                     command: np.ndarray, *, history_command: np.ndarray | None = None,
                     speed_limit: float | None = None
                     ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
        """The world model's plan alone: ``command``'s mode plan (6, 2) and the mode plans
        (3, 6, 2) [m], current lidar frame, the same as :meth:`plan_sources`'
        ``learned_lidar`` (held to ``speed_limit`` as there) and ``learned_modes_lidar``,
        without decoding the forecast or building cost maps (over half the work), for a
        planner without an MPC (the closed loop's ``learned`` row). Needs the command:
        without one the mode is chosen on the cost maps."""
        if command is None:
            raise UsageError("learned_plan: needs a command (without one plan() picks the mode "
                             "on the forecast's cost maps)")
        _check_speed_limit(speed_limit)
        occ_hist, disp, cmd_hist, _ = _check_history(history_occ, history_disp, command,
                                                     history_command, None, self.limits)
        _, modes, _ = self.decoded_forecast(occ_hist, disp, cmd_hist, decode=False)
        plan = modes[int(np.argmax(command))]
        return (plan if speed_limit is None else cap_plan_speed(plan, speed_limit)), modes

    def sampled_forecast(self, history_occ: np.ndarray, history_disp: np.ndarray,
                         history_command: np.ndarray | None,
                         sampling: SamplingConfig | None = None,
                         yaw_change: float | None = None, objects: list | None = None
                         ) -> tuple[np.ndarray, np.ndarray, int]:  # fmt: skip
        """K sampled futures of one window (``sampling``; default: ``config.sampling``'s,
        sample 0 the argmax rollout): occupancy (K, 6, X, Y, Z) uint8, each sample with
        the static world (unless ``config.static_world`` is off) and the observed moving
        objects (if ``config.dynamic_carry`` is on; ``yaw_change`` and ``objects`` as
        :meth:`forecast`'s) carried along its own plan, mode plans (K, 3, 6, 2) [m] current
        lidar frame, and the mode fed back.
        Decoded as :meth:`forecast` decodes (``config.forecast_decode``)."""
        if self.forecaster is None:
            raise UsageError("occupancy='forecast' needs a world model: this Planner has none")
        sampling = self.config.sampling.sampling() if sampling is None else sampling
        dev = self.forecaster.device
        occ_t = torch.from_numpy(np.ascontiguousarray(history_occ))[None].to(dev)
        disp_t = torch.from_numpy(history_disp.astype(np.float32))[None].to(dev)
        cmd_t = None if history_command is None else torch.from_numpy(history_command)[None]
        layers = planning_layers(self.config.costmap) if self.config.forecast_decode == "band" \
            else None  # fmt: skip
        out = self.forecaster.forecast(occ_t, disp_t, cmd_t, steps=NUM_FUTURE, sampling=sampling,
                                       layers=layers)  # fmt: skip
        occ = out.occ[0].cpu().numpy()  # (K, 6, X, Y, Z)
        modes = out.disp_modes[0].permute(0, 2, 1, 3).double().cpu().numpy()  # (K, 3, 6, 2)
        modes = chain_displacements(modes, self.config.trajectory_rule)
        mode = int(out.mode[0])
        current = np.asarray(history_occ)[-1]
        if objects is None:  # found once for all K
            objects = self.observed_moving(history_occ, history_disp, yaw_change)
        occ = np.stack([self.carry_dynamic(self.carry_static(o, current, m[mode]), history_occ,
                                           history_disp, yaw_change, m[mode], objects)
                        for o, m in zip(occ, modes, strict=True)])  # fmt: skip
        return occ, modes, mode

    def carry_static(self, forecast_occ: np.ndarray, current_occ: np.ndarray,
                     plan_lidar: np.ndarray) -> np.ndarray:  # fmt: skip
        """:func:`occplan.static_world.carry_static_world` with the frames' poses along
        ``plan_lidar`` (6, 2) [m]; the forecast unchanged while ``config.static_world`` is
        off."""
        cfg = self.config.static_world
        if not cfg.enabled:
            return forecast_occ
        poses = poses_from_waypoints(plan_lidar, self.lidar2ego)
        return carry_static_world(forecast_occ, current_occ, poses, cfg.classes)

    def carry_dynamic(self, forecast_occ: np.ndarray, history_occ: np.ndarray,
                      history_disp: np.ndarray, yaw_change: float | None,
                      plan_lidar: np.ndarray, objects: list | None = None
                      ) -> np.ndarray:  # fmt: skip
        """The forecast (6, X, Y, Z) with the moving objects of the last two history frames
        (history_occ (T, X, Y, Z), history_disp (T, 2) [m], the last step's heading change
        ``yaw_change`` [rad], None: 0) carried in along ``plan_lidar`` (6, 2) [m]
        (:mod:`occplan.dynamic_carry`); unchanged while ``config.dynamic_carry`` is off.
        ``objects``: those objects (:meth:`observed_moving` of the same history) where the
        caller has them already (K samples of one window share them); None: found here."""
        return self._dynamic_carry(forecast_occ, history_occ, history_disp, yaw_change,
                                   plan_lidar, objects)[0]

    def carried_obstacles(self, history_occ: np.ndarray, history_disp: np.ndarray,
                          yaw_change: float | None, plan_lidar: np.ndarray,
                          objects: list | None = None) -> np.ndarray | None:  # fmt: skip
        """(6, X, Y, Z) uint8: the carried moving objects alone (FREE elsewhere), placed
        along ``plan_lidar`` (6, 2) [m] as :meth:`carry_dynamic` places them (``objects``
        as its): the cells the forecast gate keeps (:meth:`costmaps_for`); None while
        ``config.dynamic_carry`` is off."""
        if not self.config.dynamic_carry.enabled:
            return None
        empty = np.full((NUM_FUTURE, *GRID_SHAPE), FREE, dtype=np.uint8)
        occ, carried = self._dynamic_carry(empty, history_occ, history_disp, yaw_change,
                                           plan_lidar, objects)  # fmt: skip
        return carried_only(carried, occ)

    def observed_moving(self, history_occ: np.ndarray, history_disp: np.ndarray,
                        yaw_change: float | None) -> list | None:  # fmt: skip
        """The moving objects the ego observed in its last two history frames, with their
        velocities (:func:`occplan.dynamic_carry.observed_objects`; arguments as
        :meth:`carry_dynamic`'s); None while ``config.dynamic_carry`` is off."""
        cfg = self.config.dynamic_carry
        if not cfg.enabled:
            return None
        history_occ = np.asarray(history_occ)
        prev_occ, prev_pose = self.previous_frame(history_occ, history_disp, yaw_change)
        return observed_objects(history_occ[-1], prev_occ, prev_pose, cfg)

    def vacated_obstacles(self, history_occ: np.ndarray, history_disp: np.ndarray,
                          yaw_change: float | None, objects: list | None = None
                          ) -> np.ndarray | None:  # fmt: skip
        """(6, X, Y) bool, current ego frame grid: the columns the observed moving objects
        (``objects`` as :meth:`carry_dynamic`'s) have left in each forecast frame
        (:func:`occplan.dynamic_carry.vacated_columns`), where the forecast's obstacles
        are dropped (:meth:`carried_keep`); None while ``config.dynamic_carry`` is off or
        its ``vacate_decel`` is None."""
        cfg = self.config.dynamic_carry
        if not cfg.enabled or cfg.vacate_decel is None:
            return None
        if objects is None:
            objects = self.observed_moving(history_occ, history_disp, yaw_change)
        return vacated_columns(objects, float(cfg.vacate_decel))

    def _dynamic_carry(self, forecast_occ, history_occ, history_disp, yaw_change, plan_lidar,
                       objects=None):  # fmt: skip
        cfg = self.config.dynamic_carry
        if not cfg.enabled:
            return forecast_occ, None
        history_occ = np.asarray(history_occ)
        if objects is None:
            objects = self.observed_moving(history_occ, history_disp, yaw_change)
        poses = poses_from_waypoints(plan_lidar, self.lidar2ego)
        return carry_dynamic_objects(forecast_occ, history_occ[-1], objects, poses, cfg)

    def plan(self, history_occ: np.ndarray, history_disp: np.ndarray,
             command: np.ndarray | None = None, *, history_command: np.ndarray | None = None,
             occupancy: OccupancySource = "forecast", future_occ: np.ndarray | None = None,
             future_poses: np.ndarray | None = None,
             yaw_change: float | None = None) -> PlanResult:  # fmt: skip
        """Plan from 5 history frames with this planner's controller.

        history_occ: (5, 200, 200, 16) class ids, each frame in its own ego frame.
        history_disp: (5, 2) [m] ego displacement into each history frame, lidar frame.
        command: (3,) one-hot [right, left, straight] or None (the planner picks by cost).
        history_command: (5, 3) commands of the history frames (default: ``command`` tiled).
        occupancy: cost-map source; ``gt`` needs ``future_occ`` (6, X, Y, Z) and
            ``future_poses`` (6, 4, 4) T_ego_now <- ego_k.
        yaw_change: [rad] heading change over the last history step (the initial steering,
            and the previous frame's pose for the forecast gate; None: 0).
        """
        plans = self.plan_sources(history_occ, history_disp, command,
                                  history_command=history_command, sources=(occupancy,),
                                  future_occ=future_occ, future_poses=future_poses,
                                  yaw_change=yaw_change)  # fmt: skip
        name = LEARNED if self.controller is None else self.controller.backend
        return plans[occupancy][name]

    def plan_sources(self, history_occ: np.ndarray, history_disp: np.ndarray,
                     command: np.ndarray | None = None, *,
                     history_command: np.ndarray | None = None,
                     sources: tuple[str, ...] = ("forecast",),
                     future_occ: np.ndarray | None = None,
                     future_poses: np.ndarray | None = None, yaw_change: float | None = None,
                     controllers: tuple | None = None, reference_lidar: np.ndarray | None = None,
                     speed_limit: float | None = None, route_lidar: np.ndarray | None = None,
                     steer: float | None = None) -> dict[str, dict[str, PlanResult]]:  # fmt: skip
        """One forecast, planned on several occupancy sources with several controllers.

        Arguments as :meth:`plan`; ``sources`` are the cost-map sources to plan on and
        ``controllers`` the MPC back ends that refine the learned plan on each (default:
        this planner's own, if any). Returns ``plans[source][name]``: ``name`` is
        :data:`LEARNED` for the learned plan alone (no MPC) and each controller's
        ``backend`` for its refinement. The world model runs once (the learned plans and
        the forecast are shared by every source; without the ``forecast`` source nothing
        is decoded, since no other source reads the forecast occupancy); each source's
        cost maps are built once and shared by its controllers. This is the planning path
        of :meth:`plan`, the evaluation and the ablations.

        reference_lidar: (6, 2) [m] a plan from elsewhere (another planner, a file) to
        refine instead of the world model's; the world model then runs only where the
        ``forecast`` source needs its occupancy (its own plan places the forecast frames).

        speed_limit: [m/s] the road's speed limit where the caller knows it (closed loop):
        the selected learned plan, hence the learned result and the MPC's reference, is
        held to it (:func:`cap_plan_speed`); None (open-loop logs): the plan as the model
        made it.

        route_lidar: (M, 2) [m] the route centreline ahead in the current lidar frame where
        the caller knows it (closed loop): ``reference: candidates`` then adds proposals
        along it (``candidates.paths`` holding "route"), their target speeds fractions of
        ``speed_limit``; None: no route proposals.

        steer: [rad] the front wheels' angle now where the caller knows it better than the
        mean curvature of the last 0.5 s (closed loop, whose planner knows the steering it
        commanded: docs/sim.md): the MPC starts from it; None: estimated from the history
        (:func:`controllers.estimate_initial_state`).
        """
        t0 = time.perf_counter()
        occ_hist, disp, cmd_hist, flags = _check_history(
            history_occ, history_disp, command, history_command, yaw_change, self.limits)
        command = None if command is None else np.asarray(command, dtype=np.float32)
        sources = tuple(sources)
        bad = [s for s in sources if s not in OCCUPANCY_SOURCES]
        if bad or not sources:
            raise DataError(f"occupancy: {bad or 'none given'} is not one of "
                            f"{OCCUPANCY_SOURCES}")  # fmt: skip
        if controllers is None:
            controllers = () if self.controller is None else (self.controller,)
        _check_speed_limit(speed_limit)
        if route_lidar is not None:
            route_lidar = polyline("route_lidar", route_lidar)
        reference = None if reference_lidar is None else check_plan(reference_lidar,
                                                                     "reference_lidar")
        forecast_occ = modes = samples = objects = None
        if "forecast" in sources:  # the observed moving objects, once for every use below
            objects = self.observed_moving(occ_hist, disp, yaw_change)
        if "forecast" in sources and self.config.sampling.enabled:
            sample_occ, sample_modes, _ = self.sampled_forecast(occ_hist, disp, cmd_hist,
                                                                yaw_change=yaw_change,
                                                                objects=objects)  # fmt: skip
            forecast_occ, modes = sample_occ[0], sample_modes[0]  # sample 0: the argmax
            samples = (sample_occ, sample_modes)
        elif "forecast" in sources:
            forecast_occ, modes = self.forecast(occ_hist, disp, cmd_hist, yaw_change, objects)
        elif reference is None:  # the other sources need the learned plans, not the occupancy
            _, modes, _ = self.decoded_forecast(occ_hist, disp, cmd_hist, decode=False)
        t_forecast = time.perf_counter() - t0

        # The mode the cost maps are warped with (forecast): the command's, else the default.
        default_mode = int(np.argmax(command)) if command is not None else CMD_STRAIGHT
        warp_plan = None if modes is None else modes[default_mode]
        previous = self.previous_frame(occ_hist, disp, yaw_change)
        carried = vacated = None
        if "forecast" in sources:
            carried = self.carried_obstacles(occ_hist, disp, yaw_change, warp_plan, objects)
            vacated = self.vacated_obstacles(occ_hist, disp, yaw_change, objects)
        plans: dict[str, dict[str, PlanResult]] = {}
        for source in sources:
            t1 = time.perf_counter()
            risk = None
            if source == "forecast" and samples is not None:
                risk = (samples[0], samples[1][:, default_mode], self.clearance_radii(
                    controllers))
            costmaps = self.costmaps_for(source, occ_hist[-1], forecast_occ, warp_plan,
                                         future_occ, future_poses, previous=previous,
                                         samples=risk, carried=carried,
                                         vacated=vacated)  # fmt: skip
            t2 = time.perf_counter()
            if reference is not None:
                mode, selection = None, "given"
            elif command is not None:
                mode, selection = default_mode, "command"
            else:
                mode, selection = self.select_mode(modes, costmaps), "cost"
            t3 = time.perf_counter()
            timings = {"forecast": t_forecast, "costmaps": t2 - t1, "mode_selection": t3 - t2}
            learned = reference if reference is not None else modes[mode]
            if speed_limit is not None and reference is None:
                learned = cap_plan_speed(learned, speed_limit)
            common = dict(learned_modes_lidar=modes, selected_mode=mode,
                          mode_selection=selection, learned_lidar=learned,
                          forecast_occ=forecast_occ, costmaps=costmaps, occupancy=source,
                          status=STATUS_UNREPRESENTABLE_HISTORY if flags else STATUS_OK,
                          warnings=tuple(flags))
            results = {LEARNED: self._flag_grid(PlanResult(
                optimized_lidar=None, optimized_poses_ego=None, mpc=None,
                timings=timings | {"total": t_forecast + t3 - t1}, **common))}
            ref, ref_name, t_ref = learned, "learned", 0.0
            if controllers and reference is None and self.config.reference == "candidates":
                t4 = time.perf_counter()
                ref, ref_name = self.candidate_reference(learned, modes, mode, disp, yaw_change,
                                                         costmaps, controllers[0], route_lidar,
                                                         speed_limit)  # fmt: skip
                t_ref = time.perf_counter() - t4
            for controller in controllers:
                t4 = time.perf_counter()
                optimized, poses, mpc = self.refine(
                    ref, disp, costmaps, yaw_change,
                    controller=self.source_controller(controller, source), steer=steer)  # fmt: skip
                t_mpc = time.perf_counter() - t4
                results[controller.backend] = self._flag_grid(PlanResult(
                    optimized_lidar=optimized, optimized_poses_ego=poses, mpc=mpc,
                    timings=timings | {"reference": t_ref, "mpc": t_mpc,
                                       "total": t_forecast + t3 - t1 + t_ref + t_mpc},
                    reference=ref_name if reference is None else "given", **common))  # fmt: skip
            plans[source] = results
        return plans

    def plan_sample(self, sample, occupancy: OccupancySource = "forecast",
                    use_command: bool = True) -> PlanResult:  # fmt: skip
        """:meth:`plan` for a :class:`occplan.data.dataset.PlanningSample` (its GT future
        feeds the ``gt`` source; ``use_command=False`` withholds the command)."""
        name = LEARNED if self.controller is None else self.controller.backend
        return self.plan_sample_sources(sample, (occupancy,), use_command)[occupancy][name]

    def plan_sample_sources(self, sample, sources: tuple[str, ...] = OCCUPANCY_SOURCES,
                            use_command: bool = True, controllers: tuple | None = None,
                            reference_lidar: np.ndarray | None = None
                            ) -> dict[str, dict[str, PlanResult]]:  # fmt: skip
        """:meth:`plan_sources` for a :class:`occplan.data.dataset.PlanningSample`."""
        return self.plan_sources(
            sample.history_occ, sample.history_disp,
            command=sample.command if use_command else None,
            history_command=sample.history_command if use_command else None,
            sources=sources, future_occ=sample.future_occ, future_poses=sample.future_poses,
            yaw_change=history_yaw_change(sample), controllers=controllers,
            reference_lidar=reference_lidar,
        )  # fmt: skip

    # --- parts ------------------------------------------------------------------------
    def candidate_reference(self, learned_lidar: np.ndarray, modes_lidar: np.ndarray | None,
                            selected_mode: int | None, history_disp: np.ndarray,
                            yaw_change: float | None, costmaps: CostMaps, controller,
                            route_lidar: np.ndarray | None = None,
                            speed_limit: float | None = None
                            ) -> tuple[np.ndarray, str]:  # fmt: skip
        """The MPC reference (6, 2) [m] of ``reference: candidates`` and its name: the best
        of the candidate set on these cost maps (:func:`occplan.proposals.choose_reference`,
        judged with ``controller``'s footprint from its estimate of the ego's speed)."""
        state = estimate_initial_state(history_disp, controller.config.limits,
                                       yaw_change=yaw_change, lidar2ego=self.lidar2ego)
        return choose_reference(learned_lidar, modes_lidar, selected_mode,
                                constant_velocity_lidar(history_disp), history_disp,
                                0.0 if yaw_change is None else float(yaw_change), state.v,
                                costmaps, footprint_discs(controller.config.limits),
                                self.config.candidates, route_lidar=route_lidar,
                                speed_limit=speed_limit)  # fmt: skip

    def source_controller(self, controller, source: str):
        """The controller that refines on ``source``: ``controller`` itself, or on ``gt``
        with ``config.gt_protocol_margin`` set (and a protocol box to extend) a copy of it
        with that ``protocol_margin``, built once per controller (results keep the
        back end's name)."""
        margin = self.config.gt_protocol_margin
        cfg = controller.config
        if source != "gt" or margin is None or not cfg.protocol_box or (
                cfg.protocol_margin == margin):  # fmt: skip
            return controller
        held = self._gt_controllers.get(id(controller))
        if held is None or held[0] is not controller:
            copy = build_controller(dataclasses.replace(cfg, protocol_margin=float(margin)),
                                    backend=controller.backend)  # fmt: skip
            held = self._gt_controllers[id(controller)] = (controller, copy)
        return held[1]

    def _flag_grid(self, result: PlanResult) -> PlanResult:
        """``result`` flagged (``beyond_grid``, a warning, status ``beyond_grid`` where it was
        'ok') when its plan leaves the current frame's observed area, the part of the cost
        maps the current frame covers (:meth:`CostMapConfig.observed_extent`: +-40 m;
        :func:`plan_beyond_grid`)."""
        if not plan_beyond_grid(result.plan_lidar, self.config.costmap.observed_extent(),
                                self.lidar2ego, self.limits):  # fmt: skip
            return result
        status = STATUS_BEYOND_GRID if result.status == STATUS_OK else result.status
        return dataclasses.replace(result, beyond_grid=True, status=status,
                                   warnings=(*result.warnings, BEYOND_GRID_WARNING))

    def refine(self, learned_lidar: np.ndarray, history_disp: np.ndarray, costmaps: CostMaps,
               yaw_change: float | None = None, controller=None, steer: float | None = None
               ) -> tuple[np.ndarray, np.ndarray, MPCResult]:  # fmt: skip
        """MPC refinement of a learned plan (6, 2) on cost maps.

        controller: the MPC back end (default: this planner's own); the initial state is
        estimated within that controller's vehicle limits, its steering ``steer`` [rad]
        (clipped to them) where given.
        Returns the optimized lidar-origin waypoints (6, 2), its rear-axle poses (6, 3) in
        the ego frame, and the controller's result (never NaN: a failed solve falls back,
        flagged in ``MPCResult.fallback``).
        """
        controller = self.controller if controller is None else controller
        if controller is None:
            raise UsageError("refine: this Planner has no controller")
        limits = controller.config.limits
        state = estimate_initial_state(history_disp, limits, yaw_change=yaw_change,
                                       lidar2ego=self.lidar2ego)  # fmt: skip
        if steer is not None:
            if not math.isfinite(steer):
                raise DataError(f"refine: steer must be finite, got {steer}")
            state = dataclasses.replace(state, steer=min(max(float(steer), -limits.max_steer),
                                                         limits.max_steer))  # fmt: skip
        reference = lidar_waypoints_to_rear_axle(learned_lidar, self.lidar2ego)
        mpc = controller.solve(state, reference, costmaps)
        optimized = rear_axle_to_lidar_waypoints(mpc.waypoints, self.lidar2ego)
        return optimized, mpc.waypoints, mpc

    def costmaps_for(self, occupancy: str, current_occ: np.ndarray,
                     forecast_occ: np.ndarray | None, warp_plan_lidar: np.ndarray | None,
                     future_occ: np.ndarray | None, future_poses: np.ndarray | None,
                     previous: tuple[np.ndarray, np.ndarray] | None = None,
                     samples: tuple[np.ndarray, np.ndarray, tuple[float, float]] | None = None,
                     carried: np.ndarray | None = None,
                     vacated: np.ndarray | None = None) -> CostMaps:  # fmt: skip
        """Cost maps of one occupancy source in the planning frame: the observed current
        frame at 0 s, then the 6 steps at 0.5 .. 3.0 s.

        previous: (occupancy (X, Y, Z), pose T_ego_now <- ego_prev (4, 4)) of the previous
        history frame (:meth:`previous_frame`): the forecast gate's motion evidence,
        needed for ``forecast`` while ``config.forecast_gate.enabled``.

        The observed frame serves the MPC steps before 0.25 s (nearest time rule): without
        it those steps would be judged on the 0.5 s map, and a forecast that smears an
        object over the ego's current position made the start look blocked (braking
        fallback on 5 % of the forecast-occupancy solves of 120 val windows).

        samples: (occupancy (K, 6, X, Y, Z), plans (K, 6, 2) [m] lidar, (r_hard, r_soft)
        [m]) of K sampled futures (``forecast`` only): risk-aware maps
        (:func:`occplan.costmap.risk.build_risk_costmaps`, each sample placed along its own
        plan, ``config.sampling.threshold``) instead of the maps of ``forecast_occ``.

        carried: (6, X, Y, Z) uint8 the carried moving objects alone (:meth:`carried_obstacles`,
        placed along ``warp_plan_lidar``; ``forecast`` only): :meth:`carried_keep`.

        vacated: (6, X, Y) bool, current ego frame grid, the columns observed moving
        objects have left (:meth:`vacated_obstacles`; ``forecast`` with ``carried`` only):
        the forecast's obstacles there are dropped (:meth:`carried_keep`).
        """
        times = KEYFRAME_DT * np.arange(0, NUM_FUTURE + 1)
        if occupancy == "forecast":
            future = forecast_occ
            poses = poses_from_waypoints(warp_plan_lidar, self.lidar2ego)
        elif occupancy == "gt":
            if future_occ is None or future_poses is None:
                raise DataError("occupancy='gt' needs future_occ (6, X, Y, Z) and future_poses "
                                "(6, 4, 4)")  # fmt: skip
            future, poses = np.asarray(future_occ), np.asarray(future_poses)
        else:
            future = np.broadcast_to(current_occ, (NUM_FUTURE, *current_occ.shape))
            poses = np.tile(np.eye(4), (NUM_FUTURE, 1, 1))
        current_occ = np.asarray(current_occ)
        future = np.asarray(future) if future is not None else None
        if future is None or future.shape != (NUM_FUTURE, *current_occ.shape):
            got = None if future is None else future.shape
            raise DataError(f"costmaps_for({occupancy!r}): expected future occupancy of shape "
                            f"({NUM_FUTURE}, *{current_occ.shape}) beside the current frame, "
                            f"got {got}")  # fmt: skip
        occ = np.concatenate([current_occ[None], future], axis=0)
        poses = np.concatenate([np.eye(4)[None], poses], axis=0)
        keep = None
        if occupancy == "forecast":
            keep = self.forecast_obstacle_keep(current_occ, previous, carried, poses[1:],
                                               vacated)  # fmt: skip
        if occupancy == "forecast" and samples is not None:
            sample_occ, plans, (r_hard, r_soft) = samples
            occ_k, poses_k = self.sample_frames(current_occ, sample_occ, plans)
            return with_road(build_risk_costmaps(occ_k, poses_k, self.config.costmap_for(occupancy),
                                                 times,
                                                 self.config.sampling.threshold, r_hard,
                                                 r_soft, obstacle_keep=keep,
                                                 calibration=self.calibration),
                             self.config.road)  # fmt: skip
        return with_road(build_costmaps(occ, poses, self.config.costmap_for(occupancy), times,
                                        obstacle_keep=keep), self.config.road)  # fmt: skip

    def forecast_obstacle_keep(self, current_occ: np.ndarray, previous, carried: np.ndarray | None,
                               poses: np.ndarray, vacated: np.ndarray | None = None
                               ) -> np.ndarray | None:  # fmt: skip
        """(7, H, W) bool: where the ``forecast`` source's obstacles may stay in the planning
        frame, the observed frame 0 then the 6 forecast steps (the forecast gate's
        :meth:`forecast_keep`, the carried objects' cells kept by :meth:`carried_keep`:
        ``carried`` (6, X, Y, Z) uint8 placed by ``poses`` (6, 4, 4) T_plan <- ego_k, less the
        columns observed moving objects have left, ``vacated``); None: keep all (gate off,
        nothing carried)."""
        keep = None
        if self.config.forecast_gate.enabled:
            keep = self.forecast_keep(current_occ, previous,
                                      KEYFRAME_DT * np.arange(0, NUM_FUTURE + 1))  # fmt: skip
        if carried is not None:
            keep = self.carried_keep(keep, carried, poses, vacated)
        return keep

    def sample_frames(self, current_occ: np.ndarray, sample_occ: np.ndarray, plans: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
        """The risk-aware maps' input of K sampled futures: occupancy (K, 7, X, Y, Z), the
        observed current frame (X, Y, Z) as frame 0 of every sample, then its forecast
        ``sample_occ`` (K, 6, X, Y, Z); poses (K, 7, 4, 4) T_plan <- ego_k, each sample
        along its own plan ``plans`` (K, 6, 2) [m] lidar frame."""
        k = len(sample_occ)
        occ_k = np.concatenate([np.broadcast_to(current_occ, (k, 1, *current_occ.shape)),
                                np.asarray(sample_occ)], axis=1)  # (K, 7, X, Y, Z)
        poses_k = np.stack([np.concatenate([np.eye(4)[None], poses_from_waypoints(
            plan, self.lidar2ego)]) for plan in plans])  # (K, 7, 4, 4)
        return occ_k, poses_k

    def sampled_obstacles(self, history_occ: np.ndarray, history_disp: np.ndarray,
                          command: np.ndarray | None = None, *,
                          history_command: np.ndarray | None = None,
                          yaw_change: float | None = None,
                          sampling: SamplingConfig | None = None) -> np.ndarray:  # fmt: skip
        """(K, 7, H, W) bool: the obstacle masks of K sampled futures (``sampling``;
        default ``config.sampling``'s) in the planning frame of the ``forecast`` source's
        maps, exactly as :meth:`plan_sources`' risk-aware maps read them: frame 0 the
        observed current frame, each sample's steps with the static world and the carried
        moving objects (:meth:`sampled_forecast`), placed along its own plan of the
        command's mode (None: straight), cut by the forecast gate with the carried objects
        kept (:meth:`forecast_obstacle_keep`). Their occupancy probability
        (:func:`occplan.costmap.calibration.calibrated_probability`) is the one the
        planner plans on; ``occplan eval-forecast`` scores and ``occplan calibrate`` fits
        that one. Arguments as :meth:`plan`."""
        occ_hist, disp, cmd_hist, _ = _check_history(history_occ, history_disp, command,
                                                     history_command, yaw_change, self.limits)
        objects = self.observed_moving(occ_hist, disp, yaw_change)
        sample_occ, sample_modes, _ = self.sampled_forecast(occ_hist, disp, cmd_hist, sampling,
                                                            yaw_change, objects)  # fmt: skip
        mode = int(np.argmax(command)) if command is not None else CMD_STRAIGHT
        plans = sample_modes[:, mode]  # (K, 6, 2), sample 0's the maps' warp plan
        carried = self.carried_obstacles(occ_hist, disp, yaw_change, plans[0], objects)
        keep = self.forecast_obstacle_keep(occ_hist[-1], self.previous_frame(
            occ_hist, disp, yaw_change), carried, poses_from_waypoints(plans[0], self.lidar2ego))
        occ_k, poses_k = self.sample_frames(occ_hist[-1], sample_occ, plans)
        return sample_masks(occ_k, poses_k, self.config.costmap_for("forecast"), keep)[0]

    def clearance_radii(self, controllers: tuple = ()) -> tuple[float, float]:
        """[m] (hard, soft) clearance radii of the MPC (disc radius + safety margin, +
        clearance buffer): the first of ``controllers``' configuration, else this
        planner's controller's, else the default MPC's. The risk-aware maps are built for
        these radii (controllers with other margins would read them as other costs)."""
        ctrl = (tuple(controllers) or ((self.controller,) if self.controller else ()))
        cfg = ctrl[0].config if ctrl else default_mpc_config()
        radius = footprint_discs(cfg.limits).radius
        return radius + cfg.safety_margin, radius + cfg.clearance_buffer

    def previous_frame(self, history_occ: np.ndarray, history_disp: np.ndarray,
                       yaw_change: float | None) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
        """The ``previous`` argument of :meth:`costmaps_for`: the previous history frame's
        occupancy (X, Y, Z) and its pose T_ego_now <- ego_prev (:func:`previous_frame_pose`),
        from the history occupancy (T, X, Y, Z), displacements (T, 2) and the last step's
        heading change [rad] (None: 0)."""
        return np.asarray(history_occ)[-2], previous_frame_pose(history_disp, yaw_change,
                                                                self.lidar2ego)  # fmt: skip

    def forecast_keep(self, current_occ: np.ndarray, previous, times: np.ndarray) -> np.ndarray:
        """(K, H, W) bool: where forecast obstacles may stay at times (K,) [s]
        (:func:`occplan.costmap.gating.reachable_mask` on the observed current and previous
        frames' obstacle masks, planning frame)."""
        if previous is None:
            raise UsageError("costmaps_for('forecast'): the forecast gate needs the previous "
                            "history frame: pass previous=(occ (X, Y, Z), T_now_prev (4, 4)), "
                            "or disable PlannerConfig.forecast_gate")  # fmt: skip
        prev_occ, prev_pose = previous
        prev_occ, prev_pose = np.asarray(prev_occ), np.asarray(prev_pose, dtype=np.float64)
        if prev_occ.shape != current_occ.shape or prev_occ.dtype != current_occ.dtype:
            raise DataError(f"costmaps_for: previous occupancy {prev_occ.dtype} "
                            f"{prev_occ.shape} differs from the current frame's "
                            f"{current_occ.dtype} {current_occ.shape}")  # fmt: skip
        if prev_pose.shape != (4, 4) or not np.all(np.isfinite(prev_pose)):
            raise DataError(f"costmaps_for: previous pose must be a finite (4, 4) T_now_prev, "
                            f"got {prev_pose.shape}")  # fmt: skip
        cfg = self.config.costmap_for("forecast")
        codes = padded_bev_codes(np.stack([prev_occ, current_occ]), cfg)
        observed, _ = warp_bev(codes, np.stack([prev_pose, np.eye(4)]), cfg)  # (2, H, W)
        return reachable_mask(times, observed[1], observed[0], self.config.forecast_gate,
                              cfg.resolution, cfg.observed_cells())  # fmt: skip

    def carried_keep(self, keep: np.ndarray | None, carried: np.ndarray, poses: np.ndarray,
                     vacated: np.ndarray | None = None) -> np.ndarray | None:  # fmt: skip
        """The forecast's obstacle keep mask (7, H, W) bool (the gate's; None: keep all)
        with the carried objects' cells (``carried`` (6, X, Y, Z) uint8, frame k placed by
        ``poses[k]`` (4, 4) T_plan <- ego_k) kept: they move as observed, not at the gate's
        bound for unknown motion. With ``dynamic_carry.beyond_view: carried``, beyond the
        current frame's observed area (maps reaching past +-40 m) only they are kept: the
        world model's far field is a guess, what the ego saw driving there is not.
        ``vacated`` (6, X, Y) bool (current ego frame grid, :meth:`vacated_obstacles`):
        frame k drops the forecast's obstacles on those columns (the carried ones stay)."""
        cfg = self.config.costmap_for("forecast")
        obstacle, _ = warp_bev(padded_bev_codes(np.asarray(carried), cfg), poses, cfg)
        if keep is None:
            if self.config.dynamic_carry.beyond_view != "carried" and vacated is None:
                return None
            keep = np.ones((len(poses) + 1, *cfg.shape), dtype=bool)
        if vacated is not None:
            left, _ = warp_bev(padded_mask_codes(np.asarray(vacated, dtype=bool)),
                               np.tile(np.eye(4), (len(poses), 1, 1)), cfg)  # fmt: skip
            keep[1:] &= ~left  # the current ego frame is the planning frame
        keep[1:] |= obstacle  # (6, H, W) planning frame
        if self.config.dynamic_carry.beyond_view == "carried":
            i0, i1, j0, j1 = cfg.observed_cells()
            outside = np.ones(cfg.shape, dtype=bool)
            outside[i0:i1, j0:j1] = False
            keep[1:, outside] = obstacle[:, outside]
        return keep

    def mode_costs(self, modes_lidar: np.ndarray, costmaps: CostMaps) -> np.ndarray:
        """(3,) score of each mode plan on the cost maps (module docstring)."""
        k = modes_lidar.shape[1]
        rear = np.stack([lidar_waypoints_to_rear_axle(m, self.lidar2ego) for m in modes_lidar])
        centers = self.footprint.centers(rear)  # (3, 6, D, 2)
        d = centers.shape[2]
        wp_times = KEYFRAME_DT * np.arange(1, k + 1)  # the waypoints' times, 0.5 .. 3.0 s
        times = np.broadcast_to(wp_times[None, :, None], centers.shape[:3])
        sdf, _ = costmaps.lookup(times.reshape(-1), centers.reshape(-1, 2))
        shortfall = np.maximum(0.0, self.config.mode_margin + self.footprint.radius
                               - sdf.reshape(3, k, d))  # fmt: skip
        off = costmaps.offroad(times.reshape(-1), centers.reshape(-1, 2))
        off = np.maximum(0.0, np.asarray(off, dtype=np.float64)).reshape(3, k, d)
        return shortfall.sum((1, 2)) + self.config.mode_offroad_weight * off.sum((1, 2))

    def select_mode(self, modes_lidar: np.ndarray, costmaps: CostMaps) -> int:
        costs = self.mode_costs(modes_lidar, costmaps)
        best = np.flatnonzero(costs <= costs.min() + 1e-9)
        return CMD_STRAIGHT if CMD_STRAIGHT in best else int(best[0])


def history_yaw_change(sample) -> float:
    """Heading change [rad] over the last history step, from the GT ego poses."""
    poses = np.asarray(sample.history_poses)
    prev = poses[-2]  # T_now <- ego_{t-1}
    return float(-np.arctan2(prev[1, 0], prev[0, 0]))


def make_controller(name: str, mpc_config: MPCConfig | None = None):
    """'osqp' / 'casadi' -> a set-up MPC back end; 'none' -> None."""
    if name == "none":
        return None
    if name not in CONTROLLERS:
        raise DataError(f"controller: {name!r} is not one of {CONTROLLERS}")
    return build_controller(mpc_config or default_mpc_config(), backend=name)
