"""Pictures of evaluated samples: ``occplan viz --results DIR --sample TOKEN``.

An evaluation keeps every sample's plans in ``records/``; the pictures need the
occupancy too, so the sample is re-read from the data root named in
``settings.json`` and the world model forecasts it again (deterministic: the
same checkpoint and inputs give the same forecast the evaluation used).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from occplan.errors import DataError
from occplan.eval.records import read_record


def load_settings(results_dir: Path):
    from occplan.eval.runner import settings_from_dict

    path = Path(results_dir) / "settings.json"
    if not path.is_file():
        raise DataError(f"{path}: not found: is {results_dir} an 'occplan eval' results directory?")
    return settings_from_dict(json.loads(path.read_text()), str(path))


def find_sample_index(dataset, token: str) -> int:
    """Window index of the window whose current frame has sample token ``token``."""
    from occplan.constants import NUM_HISTORY

    for i, (scene, start) in enumerate(dataset.index):
        if dataset.infos[scene][start + NUM_HISTORY - 1]["token"] == token:
            return i
    raise DataError(f"sample token {token!r} is not a window of this split")


def render_results_sample(results_dir: str | Path, token: str, out_dir: str | Path | None = None,
                          source: str | None = None) -> list[Path]:  # fmt: skip
    """Render the BEV figure, the GIF and the forecast strip of one evaluated sample."""
    from occplan.eval.runner import SampleEvaluator, open_dataset
    from occplan.planner import LEARNED
    from occplan.viz import SampleView, TrajectoryView, render_forecast_strip, render_gif
    from occplan.viz import render_sample as render_bev

    results_dir = Path(results_dir)
    settings = load_settings(results_dir)
    dataset = open_dataset(settings)
    index = find_sample_index(dataset, token)
    record = read_record(results_dir, index)
    if record is None:
        raise DataError(f"{results_dir}: sample {token} (index {index}) has no record yet")
    sample = dataset[index]
    source = source or settings.occupancy[0]
    planner = SampleEvaluator(settings).planner
    # the figures show every height layer of the forecast: the full decode
    planner.config = dataclasses.replace(planner.config, forecast_decode="full")
    plan = planner.plan_sample_sources(sample, (source,), settings.use_command,
                                       controllers=())[source][LEARNED]  # fmt: skip
    maps, forecast_occ = plan.costmaps, plan.forecast_occ
    trajs = []
    for name, row in record.rows.items():
        controller, _, src = name.partition("/")
        if src and src != source:
            continue
        trajs.append(TrajectoryView(name, row.traj_lidar, heading=row.heading_ego,
                                    style=controller))  # fmt: skip
    view = SampleView(token=token, current_occ=np.asarray(sample.history_occ)[-1],
                      trajectories=tuple(trajs), costmaps=maps, forecast_occ=forecast_occ,
                      gt_future_occ=sample.future_occ, lidar2ego=sample.lidar2ego,
                      title=f"{sample.scene} / {token} (cost maps: {source})")  # fmt: skip
    out_dir = Path(out_dir) if out_dir is not None else results_dir / "viz" / token
    paths = [render_bev(view, out_dir / "bev.png"), render_gif(view, out_dir / "horizon.gif")]
    if sample.future_occ is not None:
        paths.append(render_forecast_strip(forecast_occ, sample.future_occ,
                                           out_dir / "forecast_strip.png"))  # fmt: skip
    return paths


def register(sub) -> None:
    p = sub.add_parser("viz", help="render an evaluated sample: BEV figure, GIF, forecast strip")
    p.add_argument("--results", required=True, help="an 'occplan eval' results directory")
    p.add_argument("--sample", required=True, help="sample token (see per_sample.jsonl)")
    p.add_argument("--source", default=None, choices=("forecast", "gt", "copy"),
                   help="cost-map source drawn (default: the evaluation's first)")
    p.add_argument("--out", default=None, help="output directory (default RESULTS/viz/TOKEN)")
    p.set_defaults(func=_cmd)


def _cmd(args) -> int:
    for path in render_results_sample(args.results, args.sample, args.out, args.source):
        print(path)
    return 0
