"""Traffic simulation and the expert ego driver.

Vehicles follow their lane path with the Intelligent Driver Model (IDM)
against the nearest vehicle ahead on the same path whose lateral extent
overlaps theirs; pedestrians walk on the sidewalks or cross at a crosswalk.
The expert ego follows its route (road or turn path) with IDM against every
obstacle that is, or within a short constant-velocity prediction will be,
inside its corridor; it changes lanes around static blockages when the target
lane is free, slows for curves, yields to pedestrians and follows leaders.

After every simulation step the ego is checked: its footprint must not
overlap any agent box and must lie inside the drivable area; accelerations
must respect the limits. A violation raises :class:`ExpertCheckError` (the
generator then re-draws the scene from the next deterministic seed).
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass

import numpy as np
import shapely

from occplan.constants import EGO_LENGTH, EGO_REAR_AXLE_TO_CENTER, EGO_WIDTH, KEYFRAME_DT
from occplan.data.synthetic.config import ExpertLimits, SynthConfig
from occplan.data.synthetic.world import Agent, SceneLayout, box_corners

EGO_FRONT = EGO_REAR_AXLE_TO_CENTER + EGO_LENGTH / 2  # [m] rear axle -> front bumper
CORRIDOR_MARGIN = 0.45  # [m] lateral clearance the expert keeps to obstacles
IDM_HEADWAY = 1.3  # [s]
IDM_MIN_GAP = 2.5  # [m]
STATIC_STOP_GAP = 9.0  # [m] standstill gap to a static blockage when a lane change may follow
LAT_ACCEL_CHECK = 4.0  # [m/s^2] asserted bound on the ego's lateral acceleration
CAH_COOLNESS = 0.99  # weight of the CAH term in the ACC model (Treiber & Kesting's value)
LANE_END_DECEL = 2.0  # [m/s^2] braking from which on the expert watches the end of its lane
AGENT_MAX_DECEL = 7.0  # [m/s^2] braking limit of the simulated vehicles
VEHICLE_GROUPS = (0, 1, 2, 3, 10, 20)  # 20: a vehicle on its own path (a turn across the ego)


class ExpertCheckError(RuntimeError):
    """The expert ego collided, left the drivable area or broke a kinematic limit."""


@dataclass
class SimResult:
    """Keyframe states, world frame (x east, y north) [m], [rad], [m/s].

    ego: (F, 4) rear-axle x, y, yaw, speed.
    agent_pose: (F, A, 3) box-centre x, y, yaw of the visible agents ``agents``.
    agent_vel: (F, A, 2) world-frame velocity.
    """

    ego: np.ndarray
    agent_pose: np.ndarray
    agent_vel: np.ndarray
    agents: list[Agent]
    max_decel: float
    max_lat_accel: float
    min_clearance: float  # [m] smallest ego-footprint-to-agent-box distance seen
    lane_changes: int


def blend(u: np.ndarray | float) -> np.ndarray:
    """Smooth 0 -> 1 step (half cosine) of u in [0, 1]; its slope is pi/2 at u = 0.5."""
    u = np.clip(u, 0.0, 1.0)
    return 0.5 - 0.5 * np.cos(np.pi * u)


def blend_slope(u: float) -> float:
    return 0.5 * np.pi * np.sin(np.pi * np.clip(u, 0.0, 1.0)) if 0.0 < u < 1.0 else 0.0


def idm(
    v: float,
    v0: float,
    gap: float,
    dv: float,
    a_max: float,
    b: float,
    s0: float,
    headway: float = IDM_HEADWAY,
) -> float:
    """IDM acceleration [m/s^2] at speed v, desired v0, bumper gap [m], closing speed dv [m/s].

    ``headway`` [s] is the desired time gap.
    """
    if v0 < 0.1:
        free = -b if v > 0.05 else 0.0
    else:
        free = a_max * (1.0 - (max(v, 0.0) / v0) ** 4)
    if not np.isfinite(gap):
        return free
    s_star = s0 + max(0.0, v * headway + v * dv / (2.0 * np.sqrt(a_max * b)))
    return free - a_max * (s_star / max(gap, 0.1)) ** 2


def acc_cah(a_idm: float, v: float, v_lead: float, gap: float, b: float) -> float:
    """ACC acceleration [m/s^2]: IDM blended with the constant-acceleration heuristic (CAH).

    Treiber & Kesting's ACC model with the leader's acceleration taken as 0: the CAH
    acceleration is what a constant-velocity leader needs kinematically,
    ``-(v - v_lead)^2 / (2 gap)`` when closing and 0 otherwise. Where IDM asks for
    harder braking than that (a car cutting in close ahead but driving faster), the
    result eases to about ``a_cah - b``; elsewhere it is IDM's. ``b`` [m/s^2] is the
    comfortable deceleration, speeds [m/s], the bumper gap [m].
    """
    dv = v - v_lead
    a_cah = -(dv**2) / (2.0 * max(gap, 0.1)) if dv > 0 else 0.0
    if a_idm >= a_cah:
        return a_idm
    return (1.0 - CAH_COOLNESS) * a_idm + CAH_COOLNESS * (a_cah + b * np.tanh((a_idm - a_cah) / b))


def _lateral(a: Agent) -> tuple[float, float]:
    """Half extents (along, across) [m] of an agent's footprint w.r.t. its path."""
    if a.params.get("along"):
        return a.w / 2, a.l / 2
    return a.l / 2, a.w / 2


def _agent_d_and_slope(a: Agent) -> tuple[float, float]:
    lc = a.params.get("lc")
    if lc is None:
        return a.d, 0.0
    s_start, ds, d0, d1 = lc
    u = (a.s - s_start) / ds
    return d0 + (d1 - d0) * float(blend(u)), (d1 - d0) * blend_slope(u) / ds


def _all_poses(agents: list[Agent]) -> np.ndarray:
    """(A, 5) world x, y, yaw, vx, vy of every agent's box centre, vectorised per path."""
    out = np.zeros((len(agents), 5))
    by_path: dict[int, list[int]] = {}
    ds = np.zeros(len(agents))
    slopes = np.zeros(len(agents))
    for i, a in enumerate(agents):
        if a.path is None:
            out[i, :3] = (a.x, a.y, a.yaw)
            continue
        ds[i], slopes[i] = _agent_d_and_slope(a)
        by_path.setdefault(id(a.path), []).append(i)
    for idx in by_path.values():
        path = agents[idx[0]].path
        s = np.array([agents[i].s for i in idx])
        x, y, yaw = path.pose(s, ds[idx])
        out[idx, 0], out[idx, 1] = x, y
        out[idx, 2] = yaw + np.arctan(slopes[idx])
    for i, a in enumerate(agents):
        if a.path is None:
            continue
        heading = out[i, 2]
        if a.behaviour == "walk" and a.params.get("dir", 1.0) < 0:
            out[i, 2] += np.pi
            heading += np.pi
        if a.params.get("along"):
            out[i, 2] += np.pi / 2
        speed = abs(a.v)
        out[i, 3], out[i, 4] = speed * np.cos(heading), speed * np.sin(heading)
    return out


@dataclass(frozen=True)
class EgoOnPath:
    """Where the ego is in the coordinates of the scene's ego path: what the traffic sees.

    s: arc length [m] of the rear axle on ``SceneLayout.ego_path``; v: speed [m/s];
    d_lo, d_hi: the lateral offsets [m] of its centre line's band (equal outside a lane
    change; both lane offsets during one), so that followers in either lane see it.
    """

    s: float
    v: float
    d_lo: float
    d_hi: float

    @property
    def front_s(self) -> float:
        """[m] arc length of the front bumper."""
        return self.s + EGO_FRONT


class Traffic:
    """The scene's road users, stepped against an ego whose state comes from outside.

    Vehicles on a path follow it with IDM against the nearest member of their group
    ahead (the ego counts as a member of its own path's group, so followers brake for
    it), brake for pedestrians crossing in front, and play their scenario behaviour
    (varying speed, stop-then-go, cut-in in front of the ego once the gap is reached,
    stop-and-go waves, waiting for the ego to pass); pedestrians walk on the sidewalks
    or cross once the ego comes within their trigger distance. The expert
    (:func:`simulate`) and the closed-loop simulator (``occplan.sim``) share this code,
    so the dataset's traffic is exactly the traffic the simulator replays against the
    expert. Mutates the agents of ``sc`` (take a fresh layout per run).
    """

    def __init__(self, sc: SceneLayout) -> None:
        self.sc = sc
        self.agents = sc.agents
        for a in self.agents:
            if a.behaviour == "walk":
                a.params["dir"] = 1.0 if a.v >= 0 else -1.0
                a.v = abs(a.v)
        self.visible = [a for a in self.agents if a.visible]
        self.vis_idx = np.array([i for i, a in enumerate(self.agents) if a.visible],
                                dtype=np.int64)  # fmt: skip
        self.crossers_idx = [i for i, a in enumerate(self.agents) if a.behaviour == "crossing"]
        self.ego_group = 0 if sc.turn == "none" else 10

    def poses(self) -> np.ndarray:
        """(A, 5) world x, y, yaw, vx, vy of every agent's box centre (all agents)."""
        return _all_poses(self.agents)

    def accelerations(self, t: float, ego: EgoOnPath, all_pose: np.ndarray) -> dict[int, float]:
        """Play the scenario behaviours at time t [s] and return the path vehicles' IDM
        accelerations [m/s^2] by agent index; ``all_pose`` is :meth:`poses` now."""
        agents = self.agents
        ego_s, ego_v = ego.s, ego.v
        ego_front_s = ego.front_s
        # --- scenario behaviours
        for a in agents:
            if a.behaviour == "varying":
                base, amp, per = a.params["base"], a.params["amp"], a.params["period"]
                a.v_des = max(1.0, base + amp * np.sin(2 * np.pi * t / per))
                if a.params["brake_t"] <= t < a.params["brake_t"] + 2.0:
                    a.v_des = 0.0
            elif a.behaviour == "stop_then_go" and t >= a.params["t_go"]:
                a.behaviour, a.v_des = "cruise", a.params["v_go"]
            elif a.behaviour == "cut_in" and "lc" not in a.params:
                if a.s - a.l / 2 >= ego_front_s + a.params["gap"]:
                    a.params["lc"] = (a.s, a.params["len"], a.d, a.params["d_to"])
                    a.params["slow_from"] = a.s + a.params["len"]
            elif a.behaviour == "cut_in" and a.s >= a.params.get("slow_from", np.inf):
                a.v_des = max(2.0, ego_v - a.params["slow"])
                a.params["slow_from"] = np.inf
                lc_ = a.params["lc"]
                a.d, a.params["lc"] = lc_[3], None
                a.behaviour = "cruise"
            elif a.behaviour == "crossing" and "go" not in a.params:
                if a.params["s_cross"] - ego_front_s < a.params["trigger"]:
                    a.params["go"] = t + a.params["wait"]
            elif a.behaviour == "wave":
                _wave_update(a, t)
            elif a.behaviour == "wait_for_ego" and ego_front_s >= a.params["trigger_s"]:
                a.behaviour, a.v_des = "cruise", a.params["v_go"]

        # --- accelerations of path vehicles (same-group IDM)
        acc: dict[int, float] = {}
        groups: dict[int, list] = {}
        for i, a in enumerate(agents):
            if a.group in VEHICLE_GROUPS:
                d, _ = _agent_d_and_slope(a)
                lc_ = a.params.get("lc")
                d_lo, d_hi = (min(lc_[2], lc_[3]), max(lc_[2], lc_[3])) if lc_ else (d, d)
                along, across = _lateral(a)
                groups.setdefault(a.group, []).append(
                    (a.s, d_lo - across, d_hi + across, along, a.v, i)
                )
        ego_group = self.ego_group
        if ego_group in groups or ego_group == 0:
            s_c = ego_s + EGO_REAR_AXLE_TO_CENTER
            groups.setdefault(ego_group, []).append(
                (s_c, ego.d_lo - EGO_WIDTH / 2, ego.d_hi + EGO_WIDTH / 2, EGO_LENGTH / 2, ego_v,
                 -1)
            )  # fmt: skip
        walking = [
            ci
            for ci in self.crossers_idx
            if agents[ci].params.get("go") is not None
            and t >= agents[ci].params["go"]
            and agents[ci].v > 0
        ]
        walk_proj: dict[int, tuple] = {}
        if walking:
            walk_xy = np.concatenate(
                [all_pose[walking, :2], all_pose[walking, :2] + 1.5 * all_pose[walking, 3:5]]
            )
        for _g, members in groups.items():
            members.sort(key=lambda m: m[0])
            for idx, (s_i, lo_i, hi_i, al_i, _v_i, i) in enumerate(members):
                if i < 0:
                    continue
                a = agents[i]
                if a.behaviour in ("static", "virtual", "stop_then_go", "wait_for_ego"):
                    continue
                gap, v_lead = np.inf, 0.0
                for s_j, lo_j, hi_j, al_j, v_j, _j in members[idx + 1 :]:
                    if lo_j < hi_i + 0.3 and hi_j > lo_i - 0.3:
                        gap, v_lead = s_j - s_i - al_i - al_j, v_j
                        break
                if walking:
                    sp, dp = walk_proj.get(id(a.path), (None, None))
                    if sp is None:
                        sp, dp, _ = a.path.project(walk_xy)
                        walk_proj[id(a.path)] = (sp, dp)
                    d_i = 0.5 * (lo_i + hi_i)
                    for sj, dj in zip(sp, dp, strict=True):
                        if abs(dj - d_i) < (hi_i - lo_i) / 2 + 1.2 and sj > s_i:
                            gap_p = sj - s_i - al_i - 0.5
                            if gap_p < gap:
                                gap, v_lead = gap_p, 0.0
                headway = a.params.get("headway", IDM_HEADWAY)
                a_idm = idm(
                    a.v, a.v_des, gap, a.v - v_lead, a.a_max, a.b_comf, IDM_MIN_GAP, headway
                )
                if a.behaviour == "wave" and a.params["state"] == "brake":
                    a_idm = min(a_idm, -a.params["decel"])
                acc[i] = float(np.clip(a_idm, -AGENT_MAX_DECEL, a.a_max))
        return acc

    def advance(self, acc: dict[int, float], t: float, dt: float) -> None:
        """Integrate every agent over one step dt [s] from time t [s] with ``acc``."""
        for i, a in enumerate(self.agents):
            if i in acc:
                v_new = max(0.0, a.v + acc[i] * dt)
                a.s += 0.5 * (a.v + v_new) * dt
                a.v = v_new
            elif a.behaviour == "walk":
                a.s += a.params["dir"] * a.v * dt
                if a.s > a.params["hi"] or a.s < a.params["lo"]:
                    a.params["dir"] *= -1.0
            elif a.behaviour == "crossing":
                go = a.params.get("go")
                if go is not None and t >= go and a.s < a.path.length - 0.3:
                    a.v = a.v_des
                    a.s += a.v * dt
                else:
                    a.v = 0.0

    def step(self, t: float, dt: float, ego: EgoOnPath) -> None:
        """One step dt [s] from time t [s] against the ego at ``ego``."""
        self.advance(self.accelerations(t, ego, self.poses()), t, dt)

    def copy(self) -> Traffic:
        """An independent copy of the traffic's state (paths and layout shared), for
        looking ahead (the simulator's own prediction) without touching this one."""
        out = Traffic.__new__(Traffic)
        out.__dict__.update(self.__dict__)
        out.agents = [dataclasses.replace(a, params=copy.deepcopy(a.params))
                      for a in self.agents]  # fmt: skip
        out.visible = [a for a in out.agents if a.visible]
        return out


def simulate(sc: SceneLayout, cfg: SynthConfig, num_frames: int,
             trace: list | None = None) -> SimResult:  # fmt: skip
    """Run ``num_frames`` keyframes (0.5 s apart); raise ExpertCheckError on a fault.

    trace: if given, receives the expert's :class:`EgoOnPath` and rear-axle world pose
    (x, y, yaw) of every sim step (``cfg.sim_dt``), so that another run can replay it.
    """
    dt = cfg.sim_dt
    sub = int(round(KEYFRAME_DT / dt))
    n_steps = (num_frames - 1) * sub
    path = sc.ego_path
    shapely.prepare(sc.drivable)
    # curve speed limit along the ego path, with a braking-distance look-ahead
    kappa = np.abs(path.curvature)
    v_curve = np.sqrt(cfg.max_lat_accel / np.maximum(kappa, 1e-4))
    v_lim = v_curve.copy()
    ds = np.diff(path.s)
    for i in range(len(v_lim) - 2, -1, -1):
        v_lim[i] = min(v_lim[i], np.sqrt(v_lim[i + 1] ** 2 + 2 * 1.5 * ds[i]))

    agents = sc.agents
    traffic = Traffic(sc)
    visible = traffic.visible
    vis_idx = traffic.vis_idx
    lengths = np.array([a.l for a in visible])
    widths = np.array([a.w for a in visible])
    lim: ExpertLimits = sc.limits
    ego_s, ego_v = sc.ego_s0, sc.ego_v0
    ego_d = sc.ego_d0
    lc = None  # (s_start, ds, d0, d1)
    lc_done = False
    lane_changes = 0
    s0_static = STATIC_STOP_GAP if sc.ego_lanes else IDM_MIN_GAP + 1.0

    def ego_d_at(s: np.ndarray | float) -> np.ndarray:
        if lc is None:
            return np.full(np.shape(s), ego_d)
        s_start, dss, d0, d1 = lc
        return d0 + (d1 - d0) * blend((np.asarray(s) - s_start) / dss)

    def ego_pose() -> tuple[float, float, float]:
        d = float(ego_d_at(ego_s))
        slope = 0.0
        if lc is not None:
            s_start, dss, d0, d1 = lc
            slope = (d1 - d0) * blend_slope((ego_s - s_start) / dss) / dss
        x, y, yaw = path.pose(ego_s, d)
        return float(x), float(y), float(yaw) + float(np.arctan(slope))

    ego_rec = np.zeros((num_frames, 4))
    pose_rec = np.zeros((num_frames, len(visible), 3))
    vel_rec = np.zeros((num_frames, len(visible), 2))
    max_decel = 0.0
    max_lat = 0.0
    min_clear = np.inf
    prev_yaw = None
    for step in range(n_steps + 1):
        t = step * dt
        ex, ey, eyaw = ego_pose()
        all_pose = traffic.poses()
        vis_pose = all_pose[vis_idx]
        d_now = float(ego_d_at(ego_s))
        d_lo, d_hi = (min(lc[2], lc[3]), max(lc[2], lc[3])) if lc else (d_now, d_now)
        ego_here = EgoOnPath(ego_s, ego_v, d_lo, d_hi)
        if trace is not None:
            trace.append((ego_here, (ex, ey, eyaw)))
        if step % sub == 0:
            k = step // sub
            ego_rec[k] = (ex, ey, eyaw, ego_v)
            pose_rec[k] = vis_pose[:, :3]
            vel_rec[k] = vis_pose[:, 3:5]
        # --- checks on the current state
        ego_poly = shapely.Polygon(
            box_corners(
                ex + EGO_REAR_AXLE_TO_CENTER * np.cos(eyaw),
                ey + EGO_REAR_AXLE_TO_CENTER * np.sin(eyaw),
                eyaw,
                EGO_LENGTH,
                EGO_WIDTH,
            )
        )
        poses = vis_pose
        if len(visible):
            near = np.hypot(poses[:, 0] - ex, poses[:, 1] - ey) < 30.0
            if near.any():
                corners = box_corners(
                    poses[near, 0], poses[near, 1], poses[near, 2], lengths[near], widths[near]
                )
                polys = shapely.polygons(np.concatenate([corners, corners[:, :1]], axis=1))
                dist = shapely.distance(ego_poly, polys)
                min_clear = min(min_clear, float(dist.min()))
                if np.any(dist <= 0.0):
                    hit = [visible[i].name for i in np.flatnonzero(near)[dist <= 0.0]]
                    raise ExpertCheckError(f"t={t:.1f}s: ego footprint overlaps {hit}")
        if not sc.drivable.contains(ego_poly):
            raise ExpertCheckError(f"t={t:.1f}s: ego footprint leaves the drivable area")
        if prev_yaw is not None and ego_v > 0.5:
            yaw_rate = float(np.angle(np.exp(1j * (eyaw - prev_yaw)))) / dt
            max_lat = max(max_lat, abs(yaw_rate * ego_v))
        prev_yaw = eyaw
        if step == n_steps:
            break

        # --- the traffic: scenario behaviours and IDM against the ego where it is now
        acc = traffic.accelerations(t, ego_here, all_pose)

        # --- expert ego
        obstacles = _ego_obstacles(sc, agents, all_pose, ego_s, ego_x=ex, ego_y=ey, ego_v=ego_v)
        a_ego, lead_static, lead_gap = _ego_accel(
            obstacles, ego_s, ego_v, ego_d_at, v_lim, path, sc.ego_v_des, cfg, s0_static, lim
        )
        in_ending_lane = sc.lane_end is not None and abs(ego_d - sc.lane_end[1]) < 0.2
        if (
            sc.ego_lanes
            and lc is None
            and not lc_done
            and ((lead_static and lead_gap < 60.0) or in_ending_lane)
        ):
            d_cur = float(ego_d_at(ego_s))
            for d_t in sc.ego_lanes:
                if abs(abs(d_t - d_cur) - cfg.lane_width) > 0.2:
                    continue
                if _lane_free(obstacles, ego_s, ego_v, d_t, lead_gap, lim):
                    dss = float(np.clip(lim.lane_change_time * ego_v, *lim.lane_change_length))
                    lc = (ego_s, dss, d_cur, d_t)
                    lane_changes += 1
                    break
        max_decel = max(max_decel, -a_ego)

        # --- integrate
        ego_v_new = max(0.0, ego_v + a_ego * dt)
        ego_s += 0.5 * (ego_v + ego_v_new) * dt
        ego_v = ego_v_new
        if lc is not None and ego_s >= lc[0] + lc[1]:
            ego_d, lc, lc_done = lc[3], None, True
        traffic.advance(acc, t, dt)
        if ego_v > lim.max_speed:
            raise ExpertCheckError(f"t={t:.1f}s: ego speed {ego_v:.1f} m/s above {lim.max_speed}")
    if max_decel > cfg.max_decel + 1e-6:
        raise ExpertCheckError(f"ego deceleration {max_decel:.2f} m/s^2 above {cfg.max_decel}")
    if max_lat > LAT_ACCEL_CHECK:
        raise ExpertCheckError(
            f"ego lateral acceleration {max_lat:.2f} m/s^2 above {LAT_ACCEL_CHECK}"
        )
    return SimResult(
        ego_rec, pose_rec, vel_rec, visible, max_decel, max_lat, float(min_clear), lane_changes
    )


def _wave_update(a: Agent, t: float) -> None:
    """Advance a stop-and-go leader: cruise -> brake (at ``decel``) -> hold ``v_low`` -> cruise.

    Braking starts at ``t_next`` [s] and again every ``period`` [s] after it ends.
    """
    p = a.params
    if p["state"] == "cruise" and t >= p["t_next"]:
        p["state"] = "brake"
    elif p["state"] == "brake" and a.v <= p["v_low"] + 0.05:
        p["state"], p["t_hold"] = "hold", t + p["hold"]
    elif p["state"] == "hold" and t >= p["t_hold"]:
        p["state"], p["t_next"] = "cruise", t + p["period"]
    a.v_des = p["v_cruise"] if p["state"] == "cruise" else p["v_low"]


def _ego_obstacles(
    sc: SceneLayout,
    agents: list[Agent],
    all_pose: np.ndarray,
    ego_s: float,
    ego_x: float,
    ego_y: float,
    ego_v: float = 0.0,
) -> list[tuple]:
    """Obstacles projected onto the ego path: (s, d, along, across, v_along, static, pedestrian).

    Each agent near the ego contributes its current position and constant-velocity
    predictions (pedestrians up to 3 s, vehicles up to 1 s ahead).
    """
    pts, meta = [], []
    near = np.hypot(all_pose[:, 0] - ego_x, all_pose[:, 1] - ego_y) <= sc.limits.look_ahead
    for i in np.flatnonzero(near):
        a = agents[i]
        if not a.visible or a.behaviour == "walk":
            continue
        x, y, yaw, vx, vy = all_pose[i]
        is_ped = a.name == "pedestrian"
        horizons = (0.0, 1.0, 2.0, 3.0) if is_ped else ((0.0, 0.5, 1.0) if a.v > 0.2 else (0.0,))
        if a.v > 0.2 and "horizons" in a.params:
            horizons = a.params["horizons"]
        static = a.behaviour in ("static", "stop_then_go") and a.v < 0.5
        for h in horizons:
            pts.append((x + vx * h, y + vy * h))
            meta.append((a, yaw, np.hypot(vx, vy), static, is_ped))
    out = []
    if pts:
        s, d, pyaw = sc.ego_path.project(
            np.array(pts),
            s_min=ego_s - sc.limits.look_behind,
            s_max=ego_s + sc.limits.look_ahead + 20.0,
        )
        for k, (a, yaw, speed, static, is_ped) in enumerate(meta):
            rel = yaw - pyaw[k]
            hw, hl = a.w / 2, a.l / 2
            along = abs(hl * np.cos(rel)) + abs(hw * np.sin(rel))
            across = abs(hl * np.sin(rel)) + abs(hw * np.cos(rel))
            v_along = speed * np.cos(rel - (np.pi / 2 if a.params.get("along") else 0.0))
            out.append((float(s[k]), float(d[k]), along, across, float(v_along), static, is_ped))
    if sc.lane_end is not None:
        # the end of an acceleration lane: a static wall across it, watched only from the
        # distance of a comfortable stop on (so that the ego first speeds up to merge)
        s_end, d_end = sc.lane_end
        if s_end - ego_s < ego_v**2 / (2.0 * LANE_END_DECEL) + 15.0:
            out.append((s_end, d_end, 0.1, sc.ego_road.lane_width / 2, 0.0, True, False))
    return out


def _ego_accel(obstacles, ego_s, ego_v, d_plan, v_lim, path, v_des, cfg, s0_static, lim):
    """Expert acceleration [m/s^2], whether the binding leader is static, and its gap [m]."""
    v0 = min(v_des, float(np.interp(ego_s, path.s, v_lim)))
    a = idm(ego_v, v0, np.inf, 0.0, cfg.max_accel, 2.5, IDM_MIN_GAP, lim.headway)
    front = ego_s + EGO_FRONT
    lead_static, lead_gap = False, np.inf
    for s_o, d_o, along, across, v_o, static, is_ped in obstacles:
        if s_o + along < front - 0.5:
            continue
        if abs(d_o - float(d_plan(s_o))) >= across + EGO_WIDTH / 2 + CORRIDOR_MARGIN:
            continue
        gap = s_o - along - front
        s0 = s0_static if static else IDM_MIN_GAP
        v_lead = 0.0 if is_ped else max(0.0, v_o)
        a_o = idm(ego_v, v0, gap, ego_v - v_lead, cfg.max_accel, 2.5, s0, lim.headway)
        if lim.cah:
            a_o = acc_cah(a_o, ego_v, v_lead, gap, 2.5)
        if gap < 0.3:
            a_o = -cfg.max_decel
        if a_o < a:
            a = a_o
        if gap < lead_gap:
            lead_gap, lead_static = gap, static
    return float(np.clip(a, -cfg.max_decel, cfg.max_accel)), lead_static, lead_gap


def _lane_free(obstacles, ego_s, ego_v, d_t, lead_gap, lim: ExpertLimits) -> bool:
    """Whether the lane at offset d_t is free for a lane change of the ego.

    Static obstacles block it up to 30 m beyond the current blockage; moving ones
    ahead block it when closer than 8 m (plus ``lim.lane_free_headway`` x ego speed)
    plus 3 s of closing speed; moving ones behind when closer than that margin plus
    4 s of their closing speed.
    """
    front = ego_s + EGO_FRONT
    rear = front - EGO_LENGTH
    margin = 8.0 + lim.lane_free_headway * ego_v
    for s_o, d_o, along, across, v_o, static, _ped in obstacles:
        if abs(d_o - d_t) >= across + EGO_WIDTH / 2 + CORRIDOR_MARGIN + 0.3:
            continue
        if static or v_o < 0.5:
            if rear - 10.0 < s_o < front + max(lead_gap, 12.0) + 30.0:
                return False
        elif s_o - along >= front:
            if s_o - along - front < margin + 3.0 * max(0.0, ego_v - v_o):
                return False
        elif s_o + along <= rear:
            if rear - (s_o + along) < margin + 4.0 * max(0.0, v_o - ego_v):
                return False
        else:
            return False
    return True
