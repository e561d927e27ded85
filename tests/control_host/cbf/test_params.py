"""control_host/cbf/params.py: parameters from the scenario's [control.cbf] and their validation."""

from __future__ import annotations

import numpy as np
import pytest

from common.errors import InvalidArgumentError
from common.scenario import CbfSpec
from control_host.cbf.params import CbfParams


def test_params_from_spec_and_validation():
    spec = CbfSpec()
    p = CbfParams.from_spec(spec, d_min=20.0)
    assert (p.gamma, p.W, p.delta1, p.delta2, p.margin) == (
        spec.gamma,
        spec.W,
        spec.delta1,
        spec.delta2,
        spec.margin,
    )
    assert p.v_max == tuple(spec.v_max) and p.h_offset == pytest.approx(400.2)
    for kwargs, arg in (
        ({"d_min": 0.0}, "d_min"),
        ({"W": -1.0}, "W"),
        ({"v_max": (1.0,) * 5}, "v_max"),
        ({"gamma": np.nan}, "gamma"),
    ):
        with pytest.raises(InvalidArgumentError) as err:
            CbfParams(**kwargs)
        assert err.value.argument == arg
