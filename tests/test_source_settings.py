"""Per-source planner settings: on the ``gt`` source the MPC's protocol box is extended left by
PlannerConfig.gt_protocol_margin (a copy of each controller, built once), every other
source keeps the controller as given; bad margins are refused with one line."""

import dataclasses

import pytest

from occplan.errors import ConfigError
from occplan.planner import Planner, default_mpc_config, default_planner_config, make_controller

from .planner_fixtures import untimed


def test_the_gt_source_refines_with_the_extended_protocol_box():
    config = default_planner_config()
    assert config.gt_protocol_margin == 0.35 and default_mpc_config().protocol_margin == 0.0
    osqp = make_controller("osqp", untimed(default_mpc_config()))
    planner = Planner(None, config=config)
    gt = planner.source_controller(osqp, "gt")
    assert gt is not osqp and gt.backend == osqp.backend
    assert gt.config == dataclasses.replace(osqp.config, protocol_margin=0.35)
    assert gt.footprint.offsets.size == osqp.footprint.offsets.size + 3  # a second row
    assert planner.source_controller(osqp, "gt") is gt  # built once
    for source in ("forecast", "copy"):
        assert planner.source_controller(osqp, source) is osqp
    plain = Planner(None, config=dataclasses.replace(config, gt_protocol_margin=None))
    assert plain.source_controller(osqp, "gt") is osqp
    no_box = make_controller("osqp", dataclasses.replace(untimed(default_mpc_config()),
                                                         protocol_box=False))  # fmt: skip
    assert planner.source_controller(no_box, "gt") is no_box  # nothing to widen


@pytest.mark.parametrize("bad", [-0.1, 0.925, True, "wide"])
def test_bad_gt_protocol_margin_is_refused(bad):
    with pytest.raises(ConfigError, match="gt_protocol_margin"):
        dataclasses.replace(default_planner_config(), gt_protocol_margin=bad)
