"""A closed-loop run over many episodes and rows: records, resume, shards, the summary.

Episodes are the reactive synthetic scenes ``0 .. scenes-1`` of (``seed``, ``split``,
``kinds`` round robin), generated on the fly exactly as ``occplan data synth`` would
draw them for the episode's length, or, with ``data``, the first ``scenes`` scenes (by
name) of a real-format dataset in log replay (:mod:`occplan.sim.replay`). Each
(episode, row) is one record (:mod:`occplan.sim.records`); a rerun with the same
settings, planner configurations and checkpoint resumes (skips the finished records);
anything else is refused (``fingerprint.json``, :func:`sim_fingerprint`) unless
``force``. With ``workers`` K > 1, episode i goes to worker i mod K; under ``torchrun``
(WORLD_SIZE > 1 in the environment) to rank i mod WORLD_SIZE, rank 0 checking the folder
first and assembling last. Every record depends only on its episode and row, so the
records, and what is assembled from them, equal a single process's.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing as mp
import os
from dataclasses import dataclass
from pathlib import Path

from occplan.atomic import atomic_write_text
from occplan.data.synthetic.config import SCENARIO_KINDS
from occplan.errors import ConfigError, DataError
from occplan.fingerprint import fingerprint, guard_on_rank_zero, guard_output_dir
from occplan.metrics.closed_loop import EpisodeScores, write_results
from occplan.metrics.paired import REFERENCE_ROW
from occplan.sim.loop import SimConfig, run_episode
from occplan.sim.records import facts_table, read_facts, write_record
from occplan.sim.rows import DEFAULT_ROWS, LEARNED_ROWS, ROWS, build_rows, row_configs
from occplan.sim.synthetic import ReactiveSynthWorld

OWNED = ("records", "per_episode.jsonl", "table.md", "metrics.json", "facts.md")


@dataclass(frozen=True)
class SimSettings:
    """What a closed-loop run is made of (all of it goes into the fingerprint)."""

    seed: int = 1234  # scene seed (use seeds never used in training)
    scenes: int = 6  # episodes 0 .. scenes-1
    split: str = "val"
    kinds: tuple[str, ...] = SCENARIO_KINDS  # scenario kinds, round robin over the episodes
    duration: float = 8.0  # [s] closed loop per episode
    rows: tuple[str, ...] = DEFAULT_ROWS
    checkpoint: str = "occworld-tiny-synth"
    data: str | None = None  # a real-format dataset root: log replay of its scenes instead
    infos: str | None = None  # its info pickle (default: the one of ``split`` under data)

    def __post_init__(self):
        if self.scenes < 1:
            raise ConfigError(f"--scenes must be >= 1, got {self.scenes}")
        bad = [k for k in self.kinds if k not in SCENARIO_KINDS]
        if bad or not self.kinds:
            raise ConfigError(f"unknown scenario kind(s) {bad or '(none)'}; expected names "
                              f"from {list(SCENARIO_KINDS)}")  # fmt: skip
        bad = [r for r in self.rows if r not in ROWS]
        if bad or not self.rows:
            raise ConfigError(f"unknown sim row(s) {bad or '(none)'}; expected names from "
                              f"{list(ROWS)}")  # fmt: skip
        SimConfig(duration=self.duration)  # validates the duration


def _infos_path(settings: SimSettings) -> Path:
    from occplan.data.formats import infos_path

    if settings.infos is not None:
        return Path(settings.infos)
    return infos_path(settings.data, settings.split)


def _log_scenes(settings: SimSettings) -> list[str]:
    from occplan.data.formats import load_infos

    path = _infos_path(settings)
    if not path.is_file():
        raise DataError(f"{path}: info pickle not found (--data / --infos)")
    names = sorted(load_infos(path))
    if settings.scenes > len(names):
        raise ConfigError(f"{path}: holds {len(names)} scenes, --scenes asks for "
                          f"{settings.scenes}")  # fmt: skip
    return names[: settings.scenes]


def _world(settings: SimSettings, index: int):
    if settings.data is not None:
        from occplan.sim.replay import LogReplayWorld

        return LogReplayWorld(settings.data, _infos_path(settings),
                              _log_scenes(settings)[index], settings.duration)  # fmt: skip
    return ReactiveSynthWorld(index, settings.seed, settings.split, settings.kinds,
                              settings.duration)  # fmt: skip


def _episode_name(settings: SimSettings, index: int) -> str:
    """The episode id without building the world (the worlds' ``name`` rule)."""
    from occplan.data.synthetic.generate import scene_name

    if settings.data is not None:
        return _log_scenes(settings)[index]
    kind = settings.kinds[index % len(settings.kinds)]
    return f"{scene_name(settings.split, settings.seed, index)}-{kind}"


def run_shard(settings: SimSettings, out: Path, indices: list[int], planners=None,
              progress=None) -> None:  # fmt: skip
    """Run the missing records of episodes ``indices`` (every row)."""
    config = SimConfig(duration=settings.duration)
    for index in indices:
        name = _episode_name(settings, index)
        todo = [r for r in settings.rows if read_facts(out, name, r) is None]
        if todo:
            if planners is None:
                planners = build_rows(settings.rows, settings.checkpoint)
            world = _world(settings, index)
            for row in todo:
                write_record(out, run_episode(world, planners[row], config))
        if progress is not None:
            progress(len(settings.rows))


def _worker(args) -> None:
    import torch

    torch.set_num_threads(1)
    settings, out, indices = args
    run_shard(settings, out, indices)


def run_sim(settings: SimSettings, out: str | Path, workers: int = 1, force: bool = False,
            progress: bool = True) -> list[dict]:  # fmt: skip
    """Run (or resume) every record and assemble ``per_episode.jsonl`` and ``table.md``;
    returns the records' facts in episode, row order (under torchrun on rank 0; the other
    ranks return an empty list)."""
    out = Path(out)
    if workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {workers}")
    if int(os.environ.get("WORLD_SIZE", "1")) > 1:
        return _run_distributed(settings, out, force, progress)
    _guard(settings, out, force)
    indices = list(range(settings.scenes))
    from tqdm import tqdm

    bar = tqdm(total=len(indices) * len(settings.rows), desc="sim", unit="episode",
               disable=not progress, dynamic_ncols=True)  # fmt: skip
    try:
        if workers == 1:
            run_shard(settings, out, indices, progress=bar.update)
        else:
            shards = [(settings, out, indices[k::workers]) for k in range(workers)]
            with mp.get_context("spawn").Pool(workers) as pool:
                for _ in pool.imap_unordered(_worker, shards):
                    pass
            bar.update(bar.total - bar.n)
    finally:
        bar.close()
    return assemble(settings, out)


def sim_fingerprint(settings: SimSettings) -> dict:
    """What a sim folder's records were made of: the settings, the simulator's and the
    rows' resolved configurations (:func:`occplan.sim.rows.row_configs`), the checkpoint's
    SHA-256 where a world-model row runs, and in log replay the dataset's digests."""
    from occplan.config import to_dict
    from worldmodel.checkpoint import resolve_checkpoint

    log = settings.data is not None
    learned = any(r in LEARNED_ROWS for r in settings.rows)
    configs = {"sim": to_dict(SimConfig(duration=settings.duration)),
               **row_configs(settings.rows)}  # fmt: skip
    return fingerprint({**dataclasses.asdict(settings), "kind": "occplan-sim"},
                       infos_path=_infos_path(settings) if log else None,
                       data_root=settings.data if log else None,
                       checkpoints=[resolve_checkpoint(settings.checkpoint)] if learned else (),
                       configs=configs)  # fmt: skip


def _guard(settings: SimSettings, out: Path, force: bool) -> None:
    """Refuse (or with ``force`` clear) a folder holding a run of other settings, planner
    configurations or checkpoint (:func:`sim_fingerprint`)."""
    guard_output_dir(out, sim_fingerprint(settings), "sim results folder", OWNED, force=force)


def _run_distributed(settings: SimSettings, out: Path, force: bool,
                     progress: bool) -> list[dict]:  # fmt: skip
    """One torchrun rank: its episodes (i mod WORLD_SIZE), then rank 0 assembles."""
    import torch.distributed as dist

    if not dist.is_initialized():
        dist.init_process_group("gloo")
    rank, world = dist.get_rank(), dist.get_world_size()
    guard_on_rank_zero(lambda: _guard(settings, out, force))
    from tqdm import tqdm

    mine = list(range(settings.scenes))[rank::world]
    with tqdm(total=len(mine) * len(settings.rows), desc=f"sim rank {rank}", unit="episode",
              disable=not progress or rank != 0, dynamic_ncols=True) as bar:  # fmt: skip
        run_shard(settings, out, mine, progress=bar.update)
    dist.barrier()  # every record is written
    records = assemble(settings, out) if rank == 0 else []
    dist.barrier()  # the files are assembled before any rank returns
    return records


def reference_row(rows: tuple[str, ...]) -> str:
    """The row the others are paired against: ``learned`` when run, else the first."""
    return REFERENCE_ROW if REFERENCE_ROW in rows else rows[0]


def assemble(settings: SimSettings, out: Path) -> list[dict]:
    """``per_episode.jsonl``, ``metrics.json`` / ``table.md`` (the closed-loop summary,
    :func:`occplan.metrics.closed_loop.write_results`, paired against ``learned``) and
    ``facts.md`` from the records (episode, then row order)."""
    records = []
    for index in range(settings.scenes):
        name = _episode_name(settings, index)
        for row in settings.rows:
            d = read_facts(out, name, row)
            if d is None:
                raise ConfigError(f"{out}: record of episode {name}, row {row} is missing")
            records.append(d)
    atomic_write_text(out / "per_episode.jsonl",
                      "".join(json.dumps(r, sort_keys=True) + "\n" for r in records))
    scores = [EpisodeScores.from_dict(r["scores"]) for r in records]
    metadata = {k: v for k, v in dataclasses.asdict(settings).items()}
    write_results(out, scores, metadata=metadata, reference=reference_row(settings.rows))
    table = facts_table(records, settings.rows)
    kinds = sorted({r["kind"] for r in records})
    per_kind = "".join(f"\n### {k}\n\n" + facts_table([r for r in records if r["kind"] == k],
                                                      settings.rows) for k in kinds)  # fmt: skip
    atomic_write_text(out / "facts.md", f"## all kinds\n\n{table}{per_kind}")
    return records
