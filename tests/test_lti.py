"""The value type systems cross module boundaries as (issue 39): the coefficients exactly as given,
python-control's view of them, the refusals, and a loop that refuses a model of another rate."""

from __future__ import annotations

import numpy as np
import pytest

from workbench.lti import Discrete


def test_discrete_keeps_the_coefficients_as_given_and_agrees_with_python_control():
    m = Discrete((0.0, 0.05, 0.04), [1.0, -1.6, 0.69], 0.002)
    assert m.num.tolist() == [0.0, 0.05, 0.04] and m.num.dtype == float  # the leading zero kept (the ZOH delay)
    tf = m.tf
    assert tf.dt == 0.002
    z = np.exp(1j * 2 * np.pi * 7.0 * 0.002)
    assert complex(tf(z)) == pytest.approx(np.polyval(m.num, z) / np.polyval(m.den, z))
    back = Discrete.from_tf(tf)
    assert back.ts == 0.002 and complex(back.tf(z)) == pytest.approx(complex(tf(z)))
    # the command that holds the output at 2 mm: 2 / G(1)
    assert m.rest_command(2.0) * np.polyval(m.num, 1.0) / np.polyval(m.den, 1.0) == pytest.approx(2.0)


@pytest.mark.parametrize(
    "num, den, ts, message",
    [
        ([], [1.0], 0.002, "finite coefficients"),
        ([0.1, np.nan], [1.0, -0.5], 0.002, "finite coefficients"),
        ([0.1], [0.0, 1.0], 0.002, "non-zero"),
        ([0.1], [1.0, -0.5], 0.0, "sample period"),
    ],
)
def test_discrete_refuses_what_is_not_a_discrete_model(num, den, ts, message):
    with pytest.raises(ValueError, match=message):
        Discrete(num, den, ts)


def test_the_machine_file_and_an_identified_model_give_the_same_value_type():
    from workbench.machine import load_machine

    spec = load_machine()
    g = spec.nominal("x")
    assert isinstance(g, Discrete) and g.ts == spec.ts
    assert g.num.tolist() == list(spec.axes["x"].nominal_num) and g.den.tolist() == list(spec.axes["x"].nominal_den)


def test_the_servo_predictor_refuses_a_model_sampled_at_another_rate():
    from workbench.errors import FeedrateError
    from workbench.feedrate.servo import ServoPredictor

    models = {a: Discrete([0.0, 0.05, 0.04], [1.0, -1.6, 0.69], 0.001) for a in "xy"}
    with pytest.raises(FeedrateError, match="sampled at 1 ms, the loop at 2 ms"):
        ServoPredictor(models, ts=0.002, x0_mm=np.zeros(2), n_w=30, n_h=60, n_rest=30, n_ahead=30)


def test_the_conservative_run_refuses_a_model_sampled_at_another_rate():
    from workbench.errors import FeedrateError
    from workbench.feedrate.closed_loop import conservative_run
    from workbench.machine import load_machine
    from workbench.path.shapes import square

    spec = load_machine()
    models = {"x": spec.nominal("x"), "y": Discrete(spec.axes["y"].nominal_num, spec.axes["y"].nominal_den, 2 * spec.ts)}
    with pytest.raises(FeedrateError, match="the y axis model is sampled at 4 ms, the machine at 2 ms"):
        conservative_run(square(10.0), spec, models, scenario="air", v_max_mm_s=30.0, a_max_mm_s2=1000.0)
