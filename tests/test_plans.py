"""Plans from any planner: the plug-in interface, `occplan score` and `occplan refine`."""

from __future__ import annotations

import json

import numpy as np
import pytest

from occplan.cli import main
from occplan.data.dataset import WindowDataset
from occplan.errors import DataError
from occplan.eval.runner import EvalSettings, configs_of, evaluate
from occplan.planner import Planner, constant_velocity_lidar, make_controller
from occplan.planners import (
    ConstantVelocityPlanner,
    EgoObservation,
    FilePlanner,
    GTReplayPlanner,
    WorldModelPlanner,
    read_plans,
    run_planner,
    write_plans,
)

from .planner_fixtures import UNTIMED_MPC, write_micro_checkpoint

N = 2


@pytest.fixture(scope="module")
def micro_checkpoint(tmp_path_factory):
    return write_micro_checkpoint(tmp_path_factory.mktemp("ckpt") / "micro.safetensors")


@pytest.fixture(scope="module")
def samples(synthetic_data):
    ds = WindowDataset(synthetic_data.data_root, synthetic_data.infos_path)
    return [ds[i] for i in range(N)]


@pytest.fixture(scope="module")
def eval_run(synthetic_data, micro_checkpoint, tmp_path_factory):
    out = tmp_path_factory.mktemp("eval")
    settings = EvalSettings(
        data_root=str(synthetic_data.data_root), infos=str(synthetic_data.infos_path),
        checkpoint=str(micro_checkpoint), controllers=("learned", "osqp"),
        occupancy=("forecast", "gt"), max_samples=N, mpc_overrides=UNTIMED_MPC)  # fmt: skip
    evaluate(settings, out, progress=False)
    return settings, out


def test_score_reproduces_the_eval_table_from_its_per_sample_file(eval_run, synthetic_data,
                                                                  tmp_path, capsys):  # fmt: skip
    _, out = eval_run
    rc = main(["score", "--plans", str(out / "per_sample.jsonl"), "--data-root",
               str(synthetic_data.data_root), "--out", str(tmp_path)])  # --infos: the data root's
    assert rc == 0 and "osqp" in capsys.readouterr().out
    assert (tmp_path / "table.md").read_text() == (out / "table.md").read_text()


def test_refine_cv_plans_gives_the_mpc_rows_of_the_planning_path(eval_run, samples,
                                                                 synthetic_data, tmp_path):
    settings, _ = eval_run
    plans = tmp_path / "cv.jsonl"
    write_plans(plans, run_planner(ConstantVelocityPlanner(), samples))
    rc = main(["refine", "--plans", str(plans), "--data-root", str(synthetic_data.data_root),
               "--infos", str(synthetic_data.infos_path), "--occupancy", "gt",
               "--checkpoint", settings.checkpoint, "--out", str(tmp_path / "r")])  # fmt: skip
    assert rc == 0
    lines = [json.loads(x) for x in (tmp_path / "r" / "per_sample.jsonl").read_text().splitlines()]
    assert [list(x["rows"]) for x in lines] == [["learned", "osqp/gt", "cv", "gt"]] * N
    # the same as the MPC refining the cv plan on GT occupancy directly (time limits aside)
    _, mcfg = configs_of(settings)
    planner = Planner(None, make_controller("osqp", mcfg))
    for line, s in zip(lines, samples, strict=True):
        cv = constant_velocity_lidar(s.history_disp)
        np.testing.assert_array_equal(line["rows"]["learned"]["traj_lidar"], cv)
        np.testing.assert_array_equal(line["rows"]["cv"]["traj_lidar"], cv)
        direct = planner.plan_sample_sources(s, ("gt",), reference_lidar=cv)["gt"]["osqp"]
        np.testing.assert_allclose(line["rows"]["osqp/gt"]["traj_lidar"],
                                   direct.optimized_lidar, rtol=0, atol=1e-9)  # fmt: skip
    table = (tmp_path / "r" / "table.md").read_text()
    assert "| osqp | gt |" in table and "Change against the learned plan" in table


def test_planners_share_one_interface(samples, micro_checkpoint, tmp_path):
    s = samples[0]
    obs = EgoObservation.from_sample(s)
    cv = ConstantVelocityPlanner().compute_plan(obs).trajectory.xy
    np.testing.assert_array_equal(cv, constant_velocity_lidar(s.history_disp))
    gt = GTReplayPlanner(samples).compute_plan(obs).trajectory.xy
    np.testing.assert_array_equal(gt, np.where(s.gt_traj_mask[:, None] > 0, s.gt_traj, 0.0))
    wm = Planner.from_pretrained(micro_checkpoint, controller="none")
    out = WorldModelPlanner(wm).compute_plan(obs)
    np.testing.assert_array_equal(out.trajectory.xy, wm.plan_sample(s).learned_lidar)
    assert out.controls is None
    path = write_plans(tmp_path / "gt.jsonl", run_planner(GTReplayPlanner(samples), samples))
    np.testing.assert_array_equal(FilePlanner(path).compute_plan(obs).trajectory.xy, gt)
    assert set(read_plans(path)) == {x.token for x in samples}


@pytest.mark.parametrize("line, match", [
    ("not json", "not JSON"),
    ('{"traj_lidar": [[0, 1]]}', "token"),
    ('{"token": "a", "traj_lidar": [[0, 1]]}', r"\(6, 2\)"),
    ('{"token": "a", "traj_lidar": [[0, "x"]]}', "traj_lidar"),
    ('{"token": "a"}', "traj_lidar"),
])  # fmt: skip
def test_a_bad_plans_file_is_one_error_naming_its_line(tmp_path, line, match):
    path = tmp_path / "p.jsonl"
    path.write_text(line + "\n")
    with pytest.raises(DataError, match=match) as err:
        read_plans(path)
    assert "p.jsonl:1" in str(err.value)


def test_plans_of_another_split_are_refused(synthetic_data, tmp_path, capsys):
    path = write_plans(tmp_path / "p.jsonl", {"no-such-token": np.zeros((6, 2))})
    assert main(["score", "--plans", str(path), "--data-root",
                 str(synthetic_data.data_root)]) == 2  # fmt: skip
    assert "not windows of this split" in capsys.readouterr().err


def test_an_observation_carries_the_current_objects_and_never_their_future(samples):
    s = samples[0]
    obs = EgoObservation.from_sample(s)
    assert len(obs.objects) == len(s.agents)
    np.testing.assert_array_equal(obs.objects.boxes, s.agents.boxes)
    assert obs.objects.velocity.shape == (len(s.agents), 2)
    assert not hasattr(obs.objects, "fut_trajs")
    assert obs.route is None and obs.speed_limit is None


@pytest.mark.parametrize("field, value, match", [
    ("route", np.zeros((1, 2)), "route must be"),
    ("route", np.full((3, 2), np.nan), "route must be"),
    ("speed_limit", -3.0, "speed_limit must be"),
    ("objects", "cars", "objects must be"),
])  # fmt: skip
def test_a_bad_observation_field_is_one_error(samples, field, value, match):
    obs = EgoObservation.from_sample(samples[0])
    with pytest.raises(DataError, match=match):
        EgoObservation(obs.token, obs.history_occ, obs.history_disp, **{field: value})
