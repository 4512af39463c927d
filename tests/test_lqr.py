"""LQR baseline with integral action (fjm_controller.lqr): design, loop, config, case 1."""

import dataclasses
import math

import numpy as np
import pytest
import scipy.linalg

from fjm_description.config import (ConfigError, LqrConfig, PlantConfig, SynergeticConfig, check,
                                    default_parameters, load_lqr_config)
from fjm_controller.experiment import run_experiment
from fjm_controller.loop import CONTROLLERS, ControlLoop
from fjm_controller.lqr import LqrController, design_gain

COUNT = 2 * math.pi / 4000
PLANT = PlantConfig()
DT = 0.0025


def zoh(plant):
    """Eq. (7) linearised at 0 with the link-error integral, discretised by the matrix exponential (scipy)."""
    p = plant
    a = np.zeros((5, 5))
    a[0, 1] = a[2, 3] = 1.0
    a[1, 0], a[1, 2] = -(p.k + p.mgl) / p.I, p.k / p.I
    a[3, 0], a[3, 2] = p.k / p.J, -p.k / p.J
    a[4, 0] = 1.0
    b = np.zeros((5, 1))
    b[3, 0] = p.N / p.J
    m = scipy.linalg.expm(np.block([[a, b], [np.zeros((1, 6))]]) * DT)
    return m[:5, :5], m[:5, 5:]


def test_gain_is_the_discrete_riccati_solution_and_stabilises_the_model():
    """K of python-control's dlqr equals (R + B'PB)^-1 B'PA with P from scipy's DARE; |eig(A - BK)| < 1."""
    cfg = LqrConfig()
    k = design_gain(PLANT, cfg, DT)
    a, b = zoh(PLANT)
    q = np.diag([cfg.q_link, cfg.q_link_velocity, cfg.q_motor, cfg.q_motor_velocity, cfg.q_integral])
    r = np.array([[cfg.r]])
    p = scipy.linalg.solve_discrete_are(a, b, q, r)
    expected = np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a).ravel()
    np.testing.assert_allclose(k, expected, rtol=1e-6)
    assert np.abs(np.linalg.eigvals(a - b @ k[None, :])).max() < 1.0


def test_lqr_is_a_controller_of_the_loop_and_of_the_node():
    assert 'lqr' in CONTROLLERS
    loop = ControlLoop(PLANT, SynergeticConfig(), controller='lqr')
    assert loop.controller == 'lqr'
    out = loop.step(float('nan'), 0.0, (0.0,), DT)
    assert out.u == 0.0 and out.fault
    out = loop.step(0.0, 0.0, (math.nan,), DT)
    assert out.u == 0.0 and out.fault


def test_lqr_yaml_is_what_the_node_declares_and_bad_weights_are_refused():
    assert load_lqr_config() == LqrConfig()
    params = default_parameters()
    for f in dataclasses.fields(LqrConfig):
        assert params[f'lqr.{f.name}'] == getattr(LqrConfig(), f.name)
    with pytest.raises(ConfigError, match=r'lqr.r = 0.0 is outside the allowed range \(0, inf\)'):
        check('lqr.r', 0.0)


def test_new_weights_change_the_gain_and_keep_the_integral():
    ctl = LqrController(PLANT, LqrConfig(), DT)
    ctl.integral = 0.3
    before = ctl.gain.copy()
    ctl.set_gains(dataclasses.replace(LqrConfig(), q_link=1e5))
    assert ctl.integral == 0.3 and abs(ctl.gain[0]) > abs(before[0])


def test_at_rest_on_target_the_voltage_holds_gravity_and_the_integral_holds_the_disturbance():
    """On the reference state the only voltage is the flat feed-forward: (mgl sin x_sp)/N."""
    ctl = LqrController(PLANT, LqrConfig(), DT)
    r = 0.9
    x3 = r + PLANT.mgl * math.sin(r) / PLANT.k
    out = ctl.update((r, 0.0, x3, 0.0), (r, 0.0, 0.0, 0.0, 0.0), DT)
    assert out.u == pytest.approx(PLANT.mgl * math.sin(r) / PLANT.N, abs=1e-12)


_RUNS = {}


def case1(mode='fixed'):
    if mode not in _RUNS:
        _RUNS[mode] = run_experiment('paper-step', controller='lqr', measurement='encoder', shaper_mode=mode,
                                     plots=False)
    return _RUNS[mode]


@pytest.mark.parametrize('mode', ['fixed', 'min-time'])
def test_lqr_case1_on_encoders_settles_without_overshoot_and_rejects_d(mode):
    """Case 1, d = 50 N*m, encoders + Kalman: P.O. <= 0.5 %, |e_ss| <= 1 count, within 12 V, TV <= 200 V."""
    res = case1(mode)
    m = res.metrics
    for s in m['segments']:
        assert s['settling_time_s'] < (0.45 if mode == 'fixed' else 0.39)
        assert s['overshoot_pct'] <= 0.5
        assert abs(s['steady_state_error_rad']) <= COUNT
    assert m['max_abs_u_V'] <= 12.0 and m['u_total_variation_V'] <= 200.0
    # the integral holds the input disturbance: N K_z z -> d = 50 N*m by the end
    assert res.data['d_hat'][-1] == pytest.approx(50.0, rel=0.05)


# --- live: controller:=lqr -----------------------------------------------------------------

pytest_plugins = ('nodeproc',)   # the `procs` fixture: node processes, always reaped


def test_lqr_runs_live_and_its_integral_takes_the_sims_disturbance(procs):
    """sim + the controller node with controller:=lqr; d = 50 N*m switched on: it holds the link with about -50/30 V.

    The plant rests with d = 0 while the stack comes up, as fjm-run does it: the LQR does not
    recover a link that d spun up while a start-up stall held 0 V (docs/planner.md).
    """
    pytest.importorskip('rclpy')
    from nodeproc import CONFIG, Probe, wait_until_driving
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64, Float64MultiArray
    from fjm_description.config import load_plant_config
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint
    files = [CONFIG / 'plant.yaml', CONFIG / 'synergetic.yaml', CONFIG / 'pid.yaml', CONFIG / 'lqr.yaml']
    target = 0.3    # rad: gravity needs a voltage there (at 0 rad the LQR's output at rest is exactly 0 V,
    # which the sim's drive model takes for an unpowered motor that d does not act on)
    procs.start('sim', params_files=files[:1], params={'disturbance.value': 0.0})
    ctl = procs.start('synergetic', params_files=files, params={'stale_timeout': 0.25, 'controller': 'lqr'})
    with Probe('lqr_probe') as probe:
        u = probe.subscribe('/fjm/motor_voltage', Float64)
        state = probe.subscribe('/fjm/controller_state', Float64MultiArray)
        joints = probe.subscribe('/joint_states', JointState)
        # (the probe's own subscriptions may match late beside busy processes)
        procs.wait_for(lambda: len(u) > 400 and len(joints) > 0, 60, 'the controller to run')
        wait_until_driving(probe, state)
        probe.publish('/fjm/reference', JointTrajectory(joint_names=['link_joint'],
                                                        points=[JointTrajectoryPoint(positions=[target])]))
        assert probe.wait_for(lambda: abs(joints.last().position[0] - target) < COUNT, timeout=15)
        res = probe.set_parameters('sim', {'disturbance.value': 50.0}, timeout=30.0)
        assert res[0].successful, res[0].reason
        plant = load_plant_config()
        u_hold = (plant.mgl * math.sin(target) - 50.0) / plant.N   # eq. (7) at rest, V

        def holding():
            recent = [m.data for m in u.messages()[-200:]]
            return len(recent) == 200 and abs(sum(recent) / 200 - u_hold) < 0.1

        assert probe.wait_for(holding, timeout=15), 'the integral did not take the 50 N*m'
        # the 0.5-s mean of u reaches u_hold while the link is still coming back (4 counts off
        # at that instant once, beside a busy process): the link must then settle, u still holding
        back = probe.wait_for(lambda: holding() and abs(joints.last().position[0] - target) < 3 * COUNT, timeout=5)
        assert back, f'the link stayed at {joints.last().position[0]:.4f} rad for {target} rad'
        assert ctl.alive()
