"""The plant, eq. (7) with the motor line of eq. (6): physics checks against independent facts."""

import math

import numpy as np
import pytest

from fjm_description.config import PlantConfig
from fjm_sim.disturbance import Constant, Sinusoid, StartingAt, Step, from_spec
from fjm_sim.encoder import DifferenceVelocity, Encoder
from fjm_sim.plant import Friction, Plant, clamp, dynamics, energy, rk4_step

P = PlantConfig()
X0 = (0.8, -1.5, 0.2, 3.0)


def test_energy_is_conserved_without_input_or_disturbance():
    """u = d = 0: the mechanical energy of eq. (6) is a constant of the motion (the model of the
    paper: no brake of the unpowered motor)."""
    plant = Plant(P, x0=X0, substeps=10, drive_off_damping=0.0)
    e0 = energy(plant.x, P)
    drift = 0.0
    for _ in range(2000):  # 5 s, through many oscillations of the elastic joint
        plant.step(0.0, 0.0025)
        drift = max(drift, abs(energy(plant.x, P) - e0))
    assert e0 > 1.0
    assert drift / e0 < 1e-7


def test_energy_balance_with_input():
    """dE/dt equals the power N u x4 delivered by the motor (work-energy theorem)."""
    plant = Plant(P, x0=X0, substeps=20)
    u, dt = 0.7, 0.0025
    work = 0.0
    e0 = energy(plant.x, P)
    for _ in range(400):
        x4_before = plant.x[3]
        plant.step(u, dt)
        work += P.N * u * 0.5 * (x4_before + plant.x[3]) * dt  # trapezoid on the power
    np.testing.assert_allclose(energy(plant.x, P) - e0, work, rtol=2e-3)


def test_rk4_converges_at_fourth_order():
    """Halving the step divides the global error by about 2**4 = 16."""
    def f(t, x):
        return dynamics(x, 2.0 * math.sin(3 * t), 5.0, P)

    def solve(h, t_end=0.5):
        x, t = X0, 0.0
        for _ in range(int(round(t_end / h))):
            x = rk4_step(f, t, x, h)
            t += h
        return np.array(x)

    ref = solve(1e-5)
    errors = [np.abs(solve(h) - ref).max() for h in (0.02, 0.01, 0.005)]
    ratios = [errors[i] / errors[i + 1] for i in range(2)]
    for r in ratios:
        assert 12.0 < r < 20.0, ratios


def test_static_equilibrium_matches_torque_balance():
    """Constant u: the link settles where k (x3 - x1) = m g l sin x1 = N u + d (with friction to damp it)."""
    u = 0.01  # V: N u = 0.3 N*m < m g l = 0.858 N*m
    plant = Plant(P, friction=Friction(viscous=5.0), substeps=2)
    for _ in range(4000):
        plant.step(u, 0.02)
    x1, x2, x3, x4 = plant.x
    np.testing.assert_allclose(P.mgl * math.sin(x1), P.N * u, rtol=1e-3)
    np.testing.assert_allclose(P.k * (x3 - x1), P.N * u, rtol=1e-3)
    assert abs(x2) < 1e-4 and abs(x4) < 1e-4


@pytest.mark.parametrize('u, expected', [(5.0, 5.0), (13.0, 12.0), (-40.0, -12.0), (float('nan'), 0.0)])
def test_voltage_is_saturated_and_nan_never_reaches_the_motor(u, expected):
    assert clamp(u, 12.0) == expected
    plant = Plant(P)
    plant.step(u, 0.0025)
    assert plant.applied_voltage == expected
    assert all(math.isfinite(v) for v in plant.x)


def test_disturbance_models():
    assert Constant(50.0)(3.0) == 50.0
    s = Step(time=1.0, after=50.0)
    assert s(0.999) == 0.0 and s(1.0) == 50.0
    np.testing.assert_allclose(Sinusoid(2.0, math.pi, offset=1.0)(0.5), 3.0)
    assert from_spec(50) == Constant(50.0)
    assert from_spec({'kind': 'step', 'time': 2, 'after': 10})(3) == 10.0
    with pytest.raises(ValueError, match='kind'):
        from_spec({'kind': 'gust'})


def test_a_disturbance_that_starts_later_runs_on_its_own_clock_from_then():
    step = StartingAt(Step(time=0.5, after=50.0, before=10.0))
    assert step(0.0) == 0.0 and step(100.0) == 0.0          # start not known yet: none
    step = StartingAt(step.inner, start=3.0)
    assert [step(t) for t in (2.999, 3.0, 3.499, 3.5)] == [0.0, 10.0, 10.0, 50.0]
    wave = StartingAt(Sinusoid(2.0, math.pi), start=1.0)
    np.testing.assert_allclose([wave(1.0), wave(1.5)], [0.0, 2.0], atol=1e-12)


def test_disturbance_enters_the_motor_line():
    """A constant d accelerates the motor by d/J (eq. (6), second line) at rest."""
    dx = dynamics((0.0, 0.0, 0.0, 0.0), 0.0, 50.0, P)
    np.testing.assert_allclose(dx, (0.0, 0.0, 0.0, 50.0 / P.J))
    dx = dynamics((0.0, 0.0, 0.0, 0.0), 1.0, 0.0, P)
    np.testing.assert_allclose(dx[3], P.N / P.J)


@pytest.mark.parametrize('cpr', [4000, 16896])
@pytest.mark.parametrize('direction', [1, -1])
@pytest.mark.parametrize('phase', [0.0, 0.5])
def test_encoder_quantisation_error_is_bounded(cpr, direction, phase):
    enc = Encoder(cpr, direction=direction, offset=0.1, phase=phase)
    q = 2 * math.pi / cpr
    angles = np.linspace(-4.0, 4.0, 20001)
    err = np.array([enc.measure(a) - a for a in angles])
    if phase == 0.5:
        assert np.abs(err).max() <= q / 2 + 1e-12
    else:   # a floor quantiser in the counting direction: the reading lags by [0, 1) count
        e = err * direction
        assert e.max() <= 1e-12 and e.min() > -q - 1e-12
        assert e.min() < -0.9 * q          # and it does lag, by up to a count
    # counts go the configured way and the offset is the angle of count 0
    assert (enc.counts(1.0) - enc.counts(0.5)) * direction > 0
    assert enc.angle(0) == pytest.approx(0.1)


def test_paper_link_encoder_resolution():
    """1000 P/R in quadrature: 4000 counts/rev, one count per 2.5 ms is 0.63 rad/s (paper-notes)."""
    enc = Encoder.from_config(P.link_encoder)
    assert enc.counts_per_rev == 4000
    np.testing.assert_allclose(enc.resolution / 0.0025, 0.628, atol=1e-3)


def test_difference_velocity_of_a_ramp():
    v = DifferenceVelocity(window=4)
    out = [v.update(0.3 * k * 0.0025, k * 0.0025) for k in range(20)]
    assert out[0] == 0.0
    np.testing.assert_allclose(out[5:], 0.3, rtol=1e-9)


@pytest.mark.parametrize('window', [1, 4, 8])
def test_difference_velocity_spans_its_window(window):
    """On theta = t^2 the backward difference over w samples is (t_n^2 - t_(n-w)^2) / (w dt)
    = 2 t_n - w dt: it depends on the window, which a ramp would not show."""
    dt = 0.0025
    v = DifferenceVelocity(window=window)
    for n in range(40):
        t = n * dt
        out = v.update(t * t, t)
        if n >= window:
            assert out == pytest.approx(2 * t - window * dt, rel=1e-9)
