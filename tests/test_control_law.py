"""The controller's law without ROS: feedforward exactness, PI gains, anti-windup, statuses."""
import math

import numpy as np
import pytest

from dea_twin.control.law import Controller, LawConfig, gains, simulate_loop
from dea_twin.control.reference import parse_target
from dea_twin.control.status import controller_level
from dea_twin.runtime.diagnostics import ERROR, OK, WARN

SINE = "sine:offset=3.1,amplitude=0.05,freq=1"


def test_feedforward_alone_on_the_model_itself_is_the_plan(vhb):
    """Open loop on a plant equal to the model: only the hold and the ξ steps are left."""
    p = vhb.params
    run = simulate_loop(p, Controller(p, parse_target(SINE)[0], LawConfig(feedback=False)),
                        3.0, 1e-4, period_s=1e-3, delay_s=0.0)
    assert run.rms_error(1.0) < 2e-5     # zero-order hold of 1 ms, centred by the lead


def test_gains_cancel_the_kelvin_voigt_pole(vhb):
    kp, ki = gains(vhb.params, 20.0)
    wc = 2 * math.pi * 20.0
    assert kp == pytest.approx(wc * vhb.params.eta_alpha_Ns_m / vhb.params.thickness_m)
    assert 1e5 < ki / wc < 2e5            # the instantaneous stiffness at rest, ~1.35e5 Pa
    c = Controller(vhb.params, parse_target(SINE)[0])
    assert c.gain_scale(0.004) == 1.0     # 4 ms: 61° of margin at 20 Hz
    assert c.gain_scale(0.05) == pytest.approx(0.25 * math.pi / 0.05 / (2 * math.pi * 20))


def test_anti_windup_at_the_voltage_limit_and_at_zero(vhb):
    p = vhb.params
    c = Controller(p, parse_target("constant:value=3.3")[0], LawConfig(u_max_V=2500.0,
                                                                      lead_in_s=0.0))
    c.start(3.0)
    ticks = [c.tick(k * 2e-3, 3.0) for k in range(200)]   # the plant never moves
    assert all(t.clipped == "limit" and t.u_V == 2500.0 for t in ticks[1:])
    assert ticks[-1].integral_Pa == ticks[1].integral_Pa  # not wound up
    # an error of the other sign leaves the limit at once
    t = c.tick(0.402, 3.8)
    assert t.u_V < 2500.0
    c2 = Controller(p, parse_target("constant:value=3.0")[0], LawConfig(lead_in_s=0.0))
    c2.start(3.0)
    ticks = [c2.tick(k * 2e-3, 3.05) for k in range(200)]  # measured above a rest target
    assert all(t.u_V == 0.0 and t.clipped == "zero" for t in ticks[1:])
    assert ticks[-1].integral_Pa == ticks[0].integral_Pa
    assert c2.counts["clipped_zero"] >= 199


def test_live_setpoints_are_checked_and_smooth(vhb):
    c = Controller(vhb.params, parse_target(SINE)[0])
    c.start(3.0)
    for k in range(100):
        c.tick(k * 2e-3, 3.0, 2e-3)
    for bad in (math.nan, math.inf, -1.0, 0.0, 10.0):
        assert not c.set_target(bad)
    assert c.counts["setpoints_refused"] == 5
    assert c.set_target(3.2)
    refs = [c.tick(k * 2e-3, 3.0, 2e-3).lam_ref for k in range(100, 300)]
    assert np.abs(np.diff(refs)).max() < 2e-3 * 1.875 * 0.25 / 0.1 and refs[-1] == 3.2


@pytest.mark.parametrize("figures,level,needle", [
    ({"started": False}, WARN, "no measurement yet"),
    ({"started": False, "waiting_for": "a subscriber on /a/voltage_cmd"}, WARN, "waiting for"),
    ({"started": True, "timed_out": True, "measurement_age_s": 0.3,
      "measurement_timeout_s": 0.1}, ERROR, "no new measurement"),
    ({"started": True, "fault": "the measured stretch nan is outside"}, ERROR, "holding 0 V"),
    ({"started": True, "rms_error_period": 1e-4}, OK, "tracking"),
    ({"started": True, "rms_error_period": 1e-4, "clipped_limit_period": 3}, WARN, "voltage limit"),
    ({"started": True, "infeasible_period": 7}, WARN, "infeasible"),
])
def test_status_levels(figures, level, needle):
    lv, msg = controller_level({"measurement_topic": "/a/state", **figures})
    assert lv == level and needle in msg
