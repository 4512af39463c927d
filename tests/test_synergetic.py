"""The synergetic law on the exact model: eq. (10), Lemma 1's reaching time, closed-form derivatives, bad input."""

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import Phase, example, given, settings
from hypothesis import strategies as st

from fjm_description.config import PlantConfig, SynergeticConfig
from fjm_sim.plant import Plant, dynamics, rk4_step
from fjm_controller.synergetic import SynergeticLaw
from fjm_controller.trajectories import Cosine, ReferenceSample

PAPER = SynergeticConfig()
UNSAT = dataclasses.replace(PlantConfig(), u_max=1e12)  # no saturation
NONADAPTIVE = dataclasses.replace(PAPER, adaptation='off')


def analytic_psi1(psi0, t, c1=PAPER.c1, k1=PAPER.k1, beta=PAPER.beta):
    """Solution of eq. (10): z = |psi|^(2-2 beta) obeys z' = -(2-2 beta)(c1 + k1 z)."""
    p = 2.0 - 2.0 * beta
    z = (abs(psi0) ** p + c1 / k1) * np.exp(-p * k1 * t) - c1 / k1
    return np.sign(psi0) * np.clip(z, 0.0, None) ** (1.0 / p)


def reaching_time(psi0, c1=PAPER.c1, k1=PAPER.k1, beta=PAPER.beta):
    """Lemma 1 with V = psi1^2/2 and V' = -2^beta c1 V^beta - 2 k1 V (paper-notes item 4)."""
    return math.log(1.0 + k1 / c1 * abs(psi0) ** (2.0 - 2.0 * beta)) / (2.0 * k1 * (1.0 - beta))


def test_reaching_time_of_the_notes():
    """paper-notes item 4: from |psi0| = 100 the closed loop reaches the manifold in about 63 ms."""
    assert reaching_time(100.0) == pytest.approx(0.0628, abs=5e-4)
    # a state with psi1 = 100 exactly: psi1 is x4 minus phi1, and phi1 does not depend on x4
    law = SynergeticLaw(UNSAT, NONADAPTIVE)
    x = [0.2, 0.5, 0.25, 0.0]
    x[3] = 100.0 - law.virtual_controls(x, ReferenceSample(0.0))[0]
    h = 1e-5
    ts, psi = closed_loop_psi1(tuple(x), 0.0, h, t_end=0.08)
    assert psi[0] == pytest.approx(100.0)
    t_hit = ts[np.argmax(np.abs(psi) < 1e-3)]
    assert t_hit == pytest.approx(0.0628 - reaching_time(1e-3), abs=2e-3)


def closed_loop_psi1(x0, r, h=1e-4, t_end=None):
    """psi1(t) of the law (12) applied to the exact, unsaturated plant, u updated every h seconds."""
    law = SynergeticLaw(UNSAT, NONADAPTIVE)
    plant = Plant(UNSAT, x0=x0, substeps=1)
    ref = ReferenceSample(r)
    psi0 = law.virtual_controls(plant.x, ref)[0]
    t_end = t_end or 1.2 * reaching_time(psi0) + 100 * h
    ts, psis = [0.0], [psi0]
    for i in range(int(t_end / h)):
        out = law.update(plant.x, ref, h)
        plant.step(out.u, h)
        ts.append((i + 1) * h)
        psis.append(law.virtual_controls(plant.x, ref)[0])
    return np.array(ts), np.array(psis)


@settings(max_examples=20, deadline=None, derandomize=True, phases=[Phase.explicit, Phase.generate])
@given(x1=st.floats(-1.2, 1.2), x2=st.floats(-3.0, 3.0), x3=st.floats(-1.2, 1.2),
       x4=st.floats(-8.0, 8.0), r=st.floats(-1.5, 1.5))
# found by a random draw: psi0 = -0.95, 2.2e-3 off at h = 1e-5 (the |psi|^(2 beta - 1) term is stiff near 0)
@example(x1=0.2, x2=0.0, x3=-0.6503870248697083, x4=0.00025, r=-1.2507511232961313)
def test_psi1_obeys_eq10_and_reaches_zero_in_the_analytic_time(x1, x2, x3, x4, r):
    h = 1e-5
    ts, psi = closed_loop_psi1((x1, x2, x3, x4), r, h)
    psi0 = psi[0]
    # the trajectory is the solution of eq. (10), to discretisation error (first order in h,
    # see test_eq10_discretisation_error_is_first_order)
    expected = analytic_psi1(psi0, ts)
    assert np.abs(psi - expected).max() <= 0.003 * max(1.0, abs(psi0))
    # reaching time: first time |psi1| < eps, against Lemma 1 from psi0 down to eps. Below
    # about 1e-4 the sampled law holds psi1 only to O(h) (u is held while phi1' moves).
    eps = 1e-3
    if abs(psi0) > 0.1:
        reached = np.abs(psi) < eps
        assert reached.any()
        t_hit = ts[np.argmax(reached)]
        t_analytic = reaching_time(psi0) - reaching_time(eps)
        # the gap is first order in h (16 h to 100 h over the states drawn here, see
        # test_eq10_discretisation_error_is_first_order): 2 ms at most on ~50 ms
        assert abs(t_hit - t_analytic) <= 150 * h + 0.01 * t_analytic
        # and psi1 stays at the manifold once there
        assert np.abs(psi[ts > t_hit]).max() < eps


def test_eq10_discretisation_error_is_first_order():
    """The gap between the sampled law and eq. (10) halves with the update period: it is discretisation."""
    x0, r = (0.0, 0.0, 0.0, 0.0), 1.0
    gaps = []
    for h in (2e-4, 1e-4, 5e-5):
        ts, psi = closed_loop_psi1(x0, r, h, t_end=0.03)
        gaps.append(np.abs(psi - analytic_psi1(psi[0], ts)).max())
    ratios = [gaps[0] / gaps[1], gaps[1] / gaps[2]]
    assert all(1.7 < q < 2.3 for q in ratios), (gaps, ratios)


def test_eq10_holds_only_with_the_motor_line_of_eq6():
    """The law cancels the motor dynamics with J; the print of eq. (7) has I there (paper-notes item 1)."""
    x0, r, h = (0.3, 0.5, 0.1, -1.0), 1.0, 1e-5

    def psi1_rate(plant_cfg):
        law = SynergeticLaw(UNSAT, NONADAPTIVE)
        ref = ReferenceSample(r)
        psi_a = law.virtual_controls(x0, ref)[0]
        u = law.update(x0, ref, h).u
        x = rk4_step(lambda t, x: dynamics(x, u, 0.0, plant_cfg), 0.0, x0, h)
        return (law.virtual_controls(x, ref)[0] - psi_a) / h, psi_a

    rate, psi = psi1_rate(UNSAT)
    target = -(PAPER.c1 * math.copysign(abs(psi) ** (2 * PAPER.beta - 1), psi) + PAPER.k1 * psi)
    np.testing.assert_allclose(rate, target, rtol=1e-3)
    printed = dataclasses.replace(UNSAT, J=UNSAT.I)  # x4' = ... / I as printed in eq. (7)
    rate_printed, _ = psi1_rate(printed)
    assert abs(rate_printed - target) > 0.5 * abs(target)


@pytest.mark.parametrize('manifold', ['printed', 'tracking'])
def test_closed_form_phi1_derivative_matches_finite_differences(manifold):
    """phi1' of (12)/(17) (chain rule, reference terms included) against a numerical time derivative."""
    law = SynergeticLaw(UNSAT, dataclasses.replace(PAPER, manifold=manifold))
    traj = Cosine(0.8, 1.7, phase=0.3)
    x0, u, d, t0, dt = (0.4, 0.9, 0.2, -2.0), 1.3, 7.0, 0.6, 1e-5

    def flow(h):
        x = x0
        n = 20
        for _ in range(n):
            x = rk4_step(lambda t, x: dynamics(x, u, d, UNSAT), 0.0, x, h / n)
        return x

    phi1 = [law.virtual_controls(flow(s * dt), traj.sample(t0 + s * dt))[3] for s in (-1, 1)]
    numeric = (phi1[1] - phi1[0]) / (2 * dt)
    closed = law.virtual_controls(x0, traj.sample(t0))[5]
    np.testing.assert_allclose(closed, numeric, rtol=1e-6, atol=1e-6)


def test_phi2_solves_eq15_for_the_motor_angle():
    """On psi2 = 0 the link acceleration makes T3 psi3' + psi3 = 0 (eq. (18) as derived, with mgl/k)."""
    law = SynergeticLaw(UNSAT, PAPER)
    x1, x2, r = 0.7, -0.4, 1.2
    ref = ReferenceSample(r)
    phi2 = law.virtual_controls((x1, x2, 0.0, 0.0), ref)[4]
    x = (x1, x2, phi2, 0.0)  # motor angle on the manifold psi2 = 0
    psi3 = law.virtual_controls(x, ref)[2]
    psi3_dot = dynamics(x, 0.0, 0.0, UNSAT)[1] - PAPER.K * x2
    np.testing.assert_allclose(PAPER.T3 * psi3_dot + psi3, 0.0, atol=1e-9)
    # the printed gravity gain mgl/I does not
    law.phi2_gravity_gain = UNSAT.mgl / UNSAT.I
    phi2_printed = law.virtual_controls((x1, x2, 0.0, 0.0), ref)[4]
    xp = (x1, x2, phi2_printed, 0.0)
    psi3p = law.virtual_controls(xp, ref)[2]
    assert abs(PAPER.T3 * (dynamics(xp, 0, 0, UNSAT)[1] - PAPER.K * x2) + psi3p) > 0.1


def test_phi1_solves_eq14_for_the_motor_velocity():
    """On psi1 = 0 (x4 = phi1, eq. (17)) the motor angle obeys T2 psi2' + psi2 = 0, eq. (14):
    psi2' = x4 - d(phi2)/dt, the derivative taken by central differences along the model."""
    law = SynergeticLaw(UNSAT, PAPER)
    ref = ReferenceSample(1.2)
    x = [0.7, -0.4, 0.3, 0.0]
    x[3] = law.virtual_controls(x, ref)[3]          # x4 = phi1 (phi1 does not depend on x4)
    psi1, psi2, _, _, _, _ = law.virtual_controls(x, ref)
    assert abs(psi1) < 1e-12
    h = 1e-6
    xdot = dynamics(tuple(x), 0.0, 0.0, UNSAT)
    ahead = [xi + h * di for xi, di in zip(x, xdot)]
    behind = [xi - h * di for xi, di in zip(x, xdot)]
    phi2_dot = (law.virtual_controls(ahead, ref)[4] - law.virtual_controls(behind, ref)[4]) / (2 * h)
    psi2_dot = x[3] - phi2_dot
    np.testing.assert_allclose(PAPER.T2 * psi2_dot + psi2, 0.0, atol=1e-6)


def test_unsaturated_raw_pi_step_asks_for_about_880_volts():
    """paper-notes: the first sample of a raw step asks for about 880 V. That is what the pi rad
    step (pi/2 -> -pi/2) asks; the 0 -> pi/2 step the notes name asks for half of it (458 V),
    since at rest the first sample is nearly linear in the error (docs/paper-departures.md)."""
    p = UNSAT
    r0 = math.pi / 2
    law = SynergeticLaw(p, PAPER)
    x_rest = (r0, 0.0, r0 + p.mgl / p.k * math.sin(r0), 0.0)  # at rest at pi/2
    out = law.update(x_rest, ReferenceSample(-math.pi / 2), 0.0025)
    assert 850.0 < abs(out.u_unsat) < 910.0
    half = SynergeticLaw(p, PAPER).update((0.0, 0.0, 0.0, 0.0), ReferenceSample(r0), 0.0025)
    assert abs(out.u_unsat) / abs(half.u_unsat) == pytest.approx(2.0, rel=0.05)
    bounded = SynergeticLaw(PlantConfig(), PAPER).update(x_rest, ReferenceSample(-math.pi / 2), 0.0025)
    assert bounded.saturated and abs(bounded.u) == 12.0


bad = st.one_of(st.just(float('nan')), st.just(float('inf')), st.just(-float('inf')))
finite = st.floats(-1e3, 1e3)


@settings(max_examples=200, deadline=None, derandomize=True)
@given(x=st.lists(st.one_of(finite, bad), min_size=4, max_size=4),
       ref=st.lists(st.one_of(finite, bad), min_size=5, max_size=5), dt=st.one_of(st.floats(1e-4, 0.01), bad))
def test_bad_input_gives_zero_volts_and_a_flag_never_nan(x, ref, dt):
    law = SynergeticLaw(PlantConfig(), PAPER)
    law.d_hat = 3.0
    out = law.update(x, ref, dt)
    assert all(math.isfinite(v) for v in out[:9])
    inputs_ok = all(math.isfinite(v) for v in (*x, *ref, dt))
    if not inputs_ok:
        assert out.u == 0.0 and out.fault
        assert law.d_hat == 3.0  # a bad sample does not move the estimate
    else:
        assert abs(out.u) <= 12.0


@settings(max_examples=200, deadline=None, derandomize=True)
@given(x=st.tuples(st.floats(-3.0, 3.0), st.floats(-20.0, 20.0), st.floats(-3.0, 3.0), st.floats(-50.0, 50.0)),
       ref=st.tuples(st.floats(-3.0, 3.0), st.floats(-5.0, 5.0), st.floats(-50.0, 50.0), st.floats(-500.0, 500.0),
                     st.floats(-5e3, 5e3)))
def test_finite_input_gives_a_finite_bounded_voltage_and_no_fault(x, ref):
    """The other side of the bad-input test: any finite state and reference in a wide range give
    a finite voltage within +-u_max, no fault flag, and u = clamp(u_unsat)."""
    law = SynergeticLaw(PlantConfig(), PAPER)
    out = law.update(x, ref, 0.0025)
    assert out.fault == ''
    assert math.isfinite(out.u_unsat) and abs(out.u) <= 12.0
    assert out.u == max(-12.0, min(12.0, out.u_unsat))
    assert out.saturated == (abs(out.u_unsat) > 12.0)


def test_adaptation_is_frozen_while_saturated_in_its_direction():
    """No wind-up: while u is clamped at +u_max, d_hat does not move in the direction that raises u."""
    law = SynergeticLaw(PlantConfig(), PAPER)
    ref = ReferenceSample(1.0)
    for _ in range(100):
        out = law.update((0.0, 0.0, 0.0, 0.0), ref, 0.0025)
        assert out.u_unsat > 12.0 and out.saturated
    assert law.d_hat == 0.0


def test_adaptation_goes_on_while_saturated_against_its_direction():
    """Conditional integration, the other side: clamped at +u_max with psi1 > 0, the update
    lowers u, so d_hat integrates as usual (d_hat' = psi1 / (gamma J))."""
    law = SynergeticLaw(PlantConfig(), PAPER)
    x = (0.765, 1.777, 0.169, -4.599)            # u asks for about 34 V with psi1 about 2.5
    out = law.update(x, ReferenceSample(0.0), 0.0025)
    assert out.saturated and out.u_unsat > 12.0 and out.psi1 > 0.0
    np.testing.assert_allclose(law.d_hat, out.psi1 / (PAPER.gamma * PlantConfig().J) * 0.0025, rtol=1e-12)


def test_d_hat_is_bounded_by_d_max():
    law = SynergeticLaw(UNSAT, dataclasses.replace(PAPER, d_max=5.0))
    for _ in range(1000):
        law.update((0.0, 0.0, 0.0, 3.0), ReferenceSample(0.0), 0.0025)  # psi1 > 0 keeps pushing d_hat up
    assert law.d_hat == 5.0


@pytest.mark.parametrize('adaptation, rate', [('derived', 1 / (0.01 * 1.0)), ('printed', 0.01), ('off', 0.0)])
def test_adaptation_rates(adaptation, rate):
    """d_hat' = psi1/(gamma J) as derived from eq. (23); gamma psi1 as printed in eq. (25); none for (12)."""
    law = SynergeticLaw(UNSAT, dataclasses.replace(PAPER, adaptation=adaptation))
    out = law.update((0.0, 0.0, 0.0, 0.2), ReferenceSample(0.0), 0.001)
    np.testing.assert_allclose(law.d_hat, rate * out.psi1 * 0.001)
