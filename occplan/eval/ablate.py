"""``occplan ablate``: a grid of evaluation variants through the same evaluation.

A grid file (``configs/ablations/*.yaml``)::

    base:                      # EvalSettings fields shared by every variant
      controllers: [learned, osqp, casadi]
      occupancy: [forecast, gt, copy]
    variants:
      - name: default          # no overrides
      - name: dt-0.2
        mpc: {dt: 0.2}         # MPCConfig overrides (nested dicts for nested configs)
      - name: mode-by-cost
        use_command: false     # any EvalSettings field
      - name: union-maps
        planner: {costmap: {time_rule: union}}   # PlannerConfig overrides

Each variant is evaluated into ``OUT/<name>/`` (resumable like ``occplan eval``);
the combined table ``OUT/ablation.md`` / ``ablation.json`` has one row per
(variant, row); ``occplan ablate`` also plots every variant's rows into
``OUT/l2_vs_collision.png``.
"""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

from occplan.atomic import atomic_write_text
from occplan.config import load_yaml
from occplan.errors import ConfigError
from occplan.eval.runner import EvalSettings, evaluate
from occplan.metrics.results import EvalResults

NAME_RE = re.compile(r"^[A-Za-z0-9_.-]+$")
VARIANT_KEYS = {"name", "mpc", "planner"} | {
    f.name for f in dataclasses.fields(EvalSettings)
} - {"data_root", "infos", "mpc_overrides", "planner_overrides"}


def load_grid(path: str | Path, data_root: str, infos: str,
              **common) -> list[tuple[str, EvalSettings]]:
    """Variants of a grid file as (name, EvalSettings); ``common`` overrides the file's base."""
    grid = load_yaml(path)
    unknown = set(grid) - {"base", "variants"}
    if unknown:
        raise ConfigError(f"{path}: unknown top-level key(s) {sorted(unknown)}")
    base = dict(grid.get("base") or {})
    variants = grid.get("variants") or []
    if not isinstance(variants, list) or not variants:
        raise ConfigError(f"{path}: 'variants' must be a non-empty list")
    out, names = [], set()
    for i, v in enumerate(variants):
        where = f"{path}: variants[{i}]"
        if not isinstance(v, dict) or "name" not in v:
            raise ConfigError(f"{where}: expected a mapping with a 'name'")
        bad = set(v) - VARIANT_KEYS
        if bad:
            raise ConfigError(f"{where}: unknown key(s) {sorted(bad)}; "
                              f"valid: {sorted(VARIANT_KEYS)}")
        name = str(v["name"])
        if not NAME_RE.match(name) or name in names:
            raise ConfigError(f"{where}: name {name!r} must be unique and match {NAME_RE.pattern}")
        names.add(name)
        fields = {**base, **{k: val for k, val in v.items() if k not in ("name", "mpc", "planner")}}
        fields.update({k: val for k, val in common.items() if val is not None})
        for key in ("controllers", "occupancy"):
            if key in fields:
                fields[key] = tuple(fields[key])
        try:
            settings = EvalSettings(data_root=data_root, infos=infos,
                                    mpc_overrides=dict(v.get("mpc") or {}),
                                    planner_overrides=dict(v.get("planner") or {}), **fields)
        except TypeError as err:
            raise ConfigError(f"{where}: {err}") from None
        out.append((name, settings))
    return out


def run_ablation(grid_path: str | Path, data_root: str, infos: str, out_dir: str | Path,
                 workers: int = 1, **common) -> EvalResults:  # fmt: skip
    out_dir = Path(out_dir)
    combined = EvalResults(metadata={"grid": str(grid_path), "variants": []})
    for name, settings in load_grid(grid_path, data_root, infos, **common):
        print(f"== variant {name}")
        res = evaluate(settings, out_dir / name, workers=workers)
        combined.metadata["variants"].append(
            {"name": name, "settings": dataclasses.asdict(settings)})
        for row in res.rows:
            combined.add_row(f"{name}:{row.controller}", row.occupancy_source, row.metrics,
                             row.counts)  # fmt: skip
        combined.metadata["variants"][-1]["timings"] = res.metadata.get("timings", {})
    combined.to_json(out_dir / "ablation.json")
    atomic_write_text(out_dir / "ablation.md", combined.to_markdown() + "\n"
                      + timings_markdown(combined.metadata["variants"]))
    return combined


def timings_markdown(variants: list[dict]) -> str:
    """Per variant the median forecast and whole-window time [s] (the price of a row)."""
    lines = ["| variant | forecast median (s) | window median (s) |", "|---|---:|---:|"]
    for v in variants:
        t = v.get("timings") or {}
        cells = [f"{t[k]:.2f}" if k in t else "-" for k in ("forecast_median_s",
                                                            "total_median_s")]
        lines.append(f"| {v['name']} | {cells[0]} | {cells[1]} |")
    return "\n".join(lines) + "\n"


