"""Per-episode records of a closed-loop run, on disk, and the simple facts of a trace.

Layout under ``OUT``: ``records/<episode>__<row>.npz`` (the trace's arrays, the map's
route, drivable area (a polygon as WKB, or a raster) and speed limit, and the cost maps'
obstacles per replan where the planner returned cost maps) and
``records/<episode>__<row>.json`` (its facts and its closed-loop scores,
:func:`occplan.metrics.closed_loop.score_episode` on the full map, lanes included), each
written atomically, the JSON last: a record exists complete or not at all, so an
interrupted run resumes by skipping the records already there.
``per_episode.jsonl``, ``metrics.json`` / ``table.md`` (the closed-loop summary) and
``facts.md`` are assembled from the records at the end, in episode then row order (so
sharded runs equal a single process's).
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import shapely

from occplan.atomic import atomic_path, atomic_write_text
from occplan.errors import DataError
from occplan.metrics.at_fault import BoxState
from occplan.metrics.closed_loop import score_episode
from occplan.metrics.episode import DrivableRaster, EpisodeMap, EpisodeTrace, ReplanObstacles
from occplan.sim.loop import Route

RECORD_VERSION = 1
ARRAYS = ("ego", "agents", "agent_valid", "agent_size", "agent_type", "expert", "plans",
          "plan_steps", "fallback")  # fmt: skip


def record_stem(episode: str, row: str) -> str:
    return f"{episode}__{row.replace('+', '-')}"


def record_paths(out: Path, episode: str, row: str) -> tuple[Path, Path]:
    stem = record_stem(episode, row)
    return out / "records" / f"{stem}.npz", out / "records" / f"{stem}.json"


def facts(trace: EpisodeTrace) -> dict:
    """What can be said of a trace without the closed-loop metrics: whether and when the ego
    box first overlapped another road user's, the progress [m] along the route of the ego
    and of the expert, the duration [s] and the number of fallback plans."""
    first = None
    hit = None
    for t in range(len(trace.ego)):
        x, y, yaw, v = trace.ego[t]
        ego = BoxState(x, y, yaw, trace.ego_length, trace.ego_width, v).polygon()
        near = trace.agent_valid[t] & (np.hypot(trace.agents[t, :, 0] - x,
                                                trace.agents[t, :, 1] - y) < 20.0)  # fmt: skip
        for i in np.flatnonzero(near):
            ax, ay, ayaw, av = trace.agents[t, i]
            box = BoxState(ax, ay, ayaw, *trace.agent_size[i], av).polygon()
            if ego.intersects(box):
                first, hit = t, int(i)
                break
        if first is not None:
            break

    def progress(states: np.ndarray) -> float:
        route = Route(trace.map.route)
        s0 = route.project(states[0, :2])
        s = s0
        for p in states[1:, :2]:
            s = route.project(p)
        return float(s - s0)

    prog = progress(trace.ego)
    prog_expert = progress(trace.expert) if trace.expert is not None else None
    return {
        "episode": trace.episode, "kind": trace.kind, "planner": trace.planner,
        "duration": trace.duration, "any_collision": first is not None,
        "collision_time": None if first is None else first * trace.dt,
        "collision_agent": hit, "progress_m": prog, "expert_progress_m": prog_expert,
        "progress_ratio": (prog / prog_expert if prog_expert and prog_expert > 1.0 else None),
        "fallbacks": int(np.sum(trace.fallback)), "replans": int(len(trace.plan_steps)),
    }  # fmt: skip


def write_record(out: Path, trace: EpisodeTrace) -> dict:
    """Write the trace and its facts atomically (arrays first); returns the facts."""
    npz, js = record_paths(out, trace.episode, trace.planner)
    arrays = {k: np.asarray(getattr(trace, k)) for k in ARRAYS}
    m = trace.map
    arrays["route"] = np.asarray(m.route)
    if isinstance(m.drivable, shapely.Geometry):
        arrays["drivable_wkb"] = np.frombuffer(shapely.to_wkb(m.drivable), dtype=np.uint8)
    elif isinstance(m.drivable, DrivableRaster):
        arrays["drivable_mask"] = np.asarray(m.drivable.mask)
        arrays["drivable_grid"] = np.array([*m.drivable.origin, m.drivable.resolution])
    if trace.obstacles is not None:
        o = trace.obstacles
        arrays.update(obstacles_first=o.first, obstacles_times=o.times, obstacles_pose=o.pose,
                      obstacles_grid=np.array([*o.origin, o.resolution]))  # fmt: skip
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    with atomic_path(npz) as tmp:
        tmp.write_bytes(buf.getvalue())
    record = {"version": RECORD_VERSION, "dt": trace.dt, "ego_length": trace.ego_length,
              "ego_width": trace.ego_width, "ego_rear_axle_offset": trace.ego_rear_axle_offset,
              "speed_limit": m.speed_limit, **facts(trace),
              "scores": score_episode(trace).to_dict()}  # fmt: skip
    atomic_write_text(js, json.dumps(record, sort_keys=True) + "\n")
    return record


def read_facts(out: Path, episode: str, row: str) -> dict | None:
    """The facts of a finished record, or None when it is not (completely) there."""
    npz, js = record_paths(out, episode, row)
    if not (js.is_file() and npz.is_file()):
        return None
    try:
        d = json.loads(js.read_text())
    except ValueError as err:
        raise DataError(f"{js}: unreadable record ({err}); delete it to recompute") from None
    if d.get("version") != RECORD_VERSION:
        raise DataError(f"{js}: record version {d.get('version')}, expected {RECORD_VERSION}")
    return d


def load_trace(out: str | Path, episode: str, row: str) -> EpisodeTrace:
    """The :class:`EpisodeTrace` of a record (its map: route, drivable area, speed limit;
    lanes are not stored)."""
    out = Path(out)
    d = read_facts(out, episode, row)
    if d is None:
        raise DataError(f"{out}: no record of episode {episode!r}, row {row!r}")
    npz, _ = record_paths(out, episode, row)
    with np.load(npz) as z:
        a = {k: z[k] for k in z.files}
    drivable = shapely.from_wkb(a["drivable_wkb"].tobytes()) if "drivable_wkb" in a else None
    if "drivable_mask" in a:
        g = a["drivable_grid"]
        drivable = DrivableRaster(a["drivable_mask"], (float(g[0]), float(g[1])), float(g[2]))
    obstacles = None
    if "obstacles_first" in a:
        grid = a["obstacles_grid"]
        obstacles = ReplanObstacles(first=a["obstacles_first"], times=a["obstacles_times"],
                                    pose=a["obstacles_pose"], origin=(grid[0], grid[1]),
                                    resolution=float(grid[2]))  # fmt: skip
    return EpisodeTrace(
        episode=d["episode"], kind=d["kind"], planner=d["planner"], dt=d["dt"], ego=a["ego"],
        ego_length=d["ego_length"], ego_width=d["ego_width"],
        ego_rear_axle_offset=d["ego_rear_axle_offset"], agents=a["agents"],
        agent_valid=a["agent_valid"], agent_size=a["agent_size"], agent_type=a["agent_type"],
        map=EpisodeMap(route=a["route"], drivable=drivable, speed_limit=d["speed_limit"]),
        expert=a["expert"], plans=a["plans"], plan_steps=a["plan_steps"],
        fallback=a["fallback"], obstacles=obstacles)  # fmt: skip


def facts_table(records: list[dict], rows: tuple[str, ...]) -> str:
    """Markdown table per row: episodes, any-collision rate, mean progress [m] and ratio to
    the expert, mean duration [s], fallbacks."""
    lines = ["| row | episodes | any collision | progress [m] | progress / expert | "
             "duration [s] | fallbacks |", "|---|---|---|---|---|---|---|"]  # fmt: skip
    for row in rows:
        rs = [r for r in records if r["planner"] == row]
        if not rs:
            continue
        ratio = [r["progress_ratio"] for r in rs if r["progress_ratio"] is not None]
        lines.append(
            f"| {row} | {len(rs)} | {np.mean([r['any_collision'] for r in rs]):.1%} | "
            f"{np.mean([r['progress_m'] for r in rs]):.1f} | "
            f"{np.mean(ratio) if ratio else float('nan'):.3f} | "
            f"{np.mean([r['duration'] for r in rs]):.1f} | "
            f"{sum(r['fallbacks'] for r in rs)} |")  # fmt: skip
    return "\n".join(lines) + "\n"
