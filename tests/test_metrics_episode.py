"""The closed-loop episode trace validates its shapes and says which field is wrong."""

from __future__ import annotations

import numpy as np
import pytest

from occplan.errors import DataError
from occplan.metrics.episode import EpisodeMap, EpisodeTrace


def _trace(**kw):
    t, n = 5, 2
    args = dict(
        episode="e", kind="urban", planner="p", dt=0.1,
        ego=np.zeros((t, 4)), ego_length=4.1, ego_width=1.85, ego_rear_axle_offset=1.3,
        agents=np.zeros((t, n, 4)), agent_valid=np.ones((t, n), bool),
        agent_size=np.ones((n, 2)), agent_type=np.full(n, 17),
        map=EpisodeMap(route=np.array([[0.0, 0.0], [10.0, 0.0]])),
    )  # fmt: skip
    args.update(kw)
    return EpisodeTrace(**args)


def test_a_valid_trace_has_its_duration():
    assert _trace().duration == pytest.approx(0.4)


@pytest.mark.parametrize("kw, match", [
    (dict(ego=np.zeros((5, 3))), "ego must be"),
    (dict(ego=np.full((5, 4), np.nan)), "ego must be"),
    (dict(agents=np.zeros((4, 2, 4))), "agents must be"),
    (dict(agent_valid=np.ones((5, 2))), "agent_valid must be"),
    (dict(agent_size=np.ones((3, 2))), "agent_size"),
    (dict(expert=np.zeros((2, 4))), "expert must be"),
    (dict(dt=0.0), "dt must be"),
])  # fmt: skip
def test_a_bad_trace_names_its_field(kw, match):
    with pytest.raises(DataError, match=match):
        _trace(**kw)


def test_invalid_agent_steps_may_hold_nan():
    ag = np.zeros((5, 2, 4))
    ag[0, 1] = np.nan
    valid = np.ones((5, 2), bool)
    valid[0, 1] = False
    _trace(agents=ag, agent_valid=valid)
    with pytest.raises(DataError, match="non-finite"):
        _trace(agents=ag)


def test_a_route_needs_two_points():
    with pytest.raises(DataError, match="route"):
        EpisodeMap(route=np.zeros((1, 2)))
