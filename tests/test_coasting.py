"""The coasting plant's speed envelope and the drive's over-speed cut-out (fjm_sim.coasting).

Checked against the RK4 plant itself with the drive off (the envelope is a bound the plant must
never beat), against conservation of energy, and in the closed loop starved of ticks, where the
loop runs away with or without the cut-out but the joints stay under the URDF's 30 rad/s only with it.
"""

from __future__ import annotations

import numpy as np
import pytest

from fjm_controller.experiment import SUBSTEPS, _configs, load_scenario
from fjm_controller.loop import ControlLoop
from fjm_description.config import load_plant_config
from fjm_description.limits import load_limits
from fjm_sim.coasting import DriveOffEnvelope, OverspeedCutout
from fjm_sim.encoder import Encoder
from fjm_sim.plant import DRIVE_OFF_DAMPING, EndStops, Plant

CFG = load_plant_config()
LIMITS = load_limits()
VMAX = LIMITS.link.velocity          # rad/s, the URDF's (30), the same for the motor side


def _coast(x0, seconds=3.0, dt=0.0005):
    """Highest |x2|, |x4| (rad/s) of the sim's plant from ``x0`` with the drive off, and its energies."""
    plant = Plant(CFG, x0, substeps=4)
    v1, v4 = abs(x0[1]), abs(x0[3])
    energy = []
    for _ in range(int(seconds / dt)):
        x = plant.step(0.0, dt)
        v1, v4 = max(v1, abs(x[1])), max(v4, abs(x[3]))
        energy.append(0.5 * CFG.I * x[1] ** 2 + 0.5 * CFG.J * x[3] ** 2 + 0.5 * CFG.k * (x[0] - x[2]) ** 2
                      - CFG.mgl * np.cos(x[0]))
    return v1, v4, np.array(energy)


def _states(n, seed):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        x1 = rng.uniform(-2.0, 2.0)
        yield (x1, rng.uniform(-20.0, 20.0), x1 + rng.uniform(-0.5, 0.5), rng.uniform(-30.0, 30.0))


def test_the_envelope_bounds_the_coasting_plant_and_is_close_to_it():
    env = DriveOffEnvelope(CFG, DRIVE_OFF_DAMPING)
    over_link, over_motor = [], []
    for x0 in _states(40, seed=3):
        v1, v4, energy = _coast(x0)
        # energy only leaves the coasting plant (the shorted motor's brake): an independent check of the sim
        assert np.all(np.diff(energy) <= 1e-9), x0
        b1, b4 = env.peak_speeds(x0)
        over_link.append(b1 - v1)
        over_motor.append(b4 - v4)
    # a bound: never under the plant; and a useful one (measured: 0.06-3.1 rad/s over on the link)
    assert min(over_link) >= 0.0 and min(over_motor) >= 0.0, (min(over_link), min(over_motor))
    assert max(over_link) <= 4.0 and max(over_motor) <= 1.0, (max(over_link), max(over_motor))


def test_a_state_under_the_speed_limits_can_still_be_past_stopping():
    """Both speeds under 30 rad/s, the motor side 1.5 rad ahead: coasting, the spring throws the link past 30 rad/s."""
    env = DriveOffEnvelope(CFG, DRIVE_OFF_DAMPING)
    x0 = (0.0, 20.0, 1.5, 28.0)
    v1, _, _ = _coast(x0)
    assert v1 > VMAX                                      # the plant itself
    assert 'link would reach' in env.violation(x0, VMAX, VMAX)
    # the same speeds with the spring relaxed: coasting keeps them, nothing to report
    v1, v4, _ = _coast((0.0, 24.0, 0.0, 24.0))
    assert max(v1, v4) < VMAX and env.violation((0.0, 24.0, 0.0, 24.0), VMAX, VMAX) == ''


def test_the_loop_faults_on_a_state_it_could_no_longer_stop():
    gains = load_scenario('paper-step')
    plant_cfg, synergetic, pid, lqr = _configs(dict(gains.parameters), gains.source)
    loop = ControlLoop(plant_cfg, synergetic, estimator='exact', limits=LIMITS)
    x0 = (0.0, 20.0, 1.5, 28.0)
    out = loop.step(x0[0], x0[2], (0.0,), 0.0025, exact_state=x0)
    assert out.fault == 'limit' and out.u == 0.0
    assert 'would reach' in loop.limit_violation


def test_the_cutout_holds_a_motor_at_12_volts_under_the_limits_and_drives_again():
    """A host that stalls with 12 V on the motor (the actuator holds it): the motor would pass 30 rad/s in
    0.08 s; the drive's cut-out keeps both joints under 30 rad/s and lets the drive on again."""
    free = Plant(CFG, substeps=10)
    guarded = Plant(CFG, substeps=10, overspeed=OverspeedCutout.from_limits(CFG, LIMITS, DRIVE_OFF_DAMPING),
                    end_stops=EndStops.from_limits(LIMITS))
    free_peak = guarded_peak = 0.0
    on = 0
    for _ in range(1200):                                  # 3 s at 400 Hz
        xf, xg = free.step(12.0, 0.0025), guarded.step(12.0, 0.0025)
        free_peak = max(free_peak, abs(xf[1]), abs(xf[3]))
        guarded_peak = max(guarded_peak, abs(xg[1]), abs(xg[3]))
        on += guarded.applied_voltage != 0.0
    assert free_peak > 2 * VMAX
    assert guarded_peak < VMAX, guarded_peak
    assert guarded.overspeed.trips >= 2 and 0 < on < 1200      # off, on again, off again ...


@pytest.mark.parametrize('on, period, phase', [(0.027, 0.050, 0.01), (0.020, 0.035, 0.01)])
def test_a_starved_loop_that_runs_away_stays_under_the_speed_limit_with_the_cutout(on, period, phase):
    """Case 1 with ``on`` s of every ``period`` without ticks (the actuator holding the last command):
    the loop runs away offline too, with ideal timing otherwise. With the drive's cut-out no joint
    passes 30 rad/s; without it one does (measured: 43-55 rad/s)."""
    sc = load_scenario('paper-step')
    plant_cfg, gains, pid_cfg, lqr_cfg = _configs(dict(sc.parameters), sc.source)
    peaks = {}
    for guarded in (False, True):
        cutout = OverspeedCutout.from_limits(plant_cfg, LIMITS, DRIVE_OFF_DAMPING) if guarded else None
        plant = Plant(plant_cfg, sc.initial_state, disturbance=sc.disturbance, substeps=SUBSTEPS,
                      end_stops=EndStops.from_limits(LIMITS), overspeed=cutout)
        link_enc, motor_enc = Encoder.from_config(plant_cfg.link_encoder), Encoder.from_config(plant_cfg.motor_encoder)
        loop = ControlLoop(plant_cfg, gains, pid=pid_cfg, lqr=lqr_cfg, limits=LIMITS)
        loop.reset(link_enc.measure(plant.x[0]), motor_enc.measure(plant.x[2]))
        ticks = int(round((period - on) / 0.0025))
        t, dt_prev, k, peak, faults = 0.0, 0.0025, int(phase / 0.0025), 0.0, set()
        while t < 1.5:
            dt = on + 0.0025 if k % ticks == ticks - 1 else 0.0025
            k += 1
            x = plant.x
            out = loop.step(link_enc.measure(x[0]), motor_enc.measure(x[2]), sc.trajectory.sample(t), dt_prev)
            faults.add(out.fault)
            plant.step(out.u, dt)          # gaps under the actuator's 50 ms timeout: the command holds
            dt_prev, t = dt, t + dt
            peak = max(peak, abs(plant.x[1]), abs(plant.x[3]))
        assert 'limit' in faults, (guarded, faults)        # the starved loop ran away either way
        peaks[guarded] = peak
    assert peaks[False] > VMAX and peaks[True] < VMAX, peaks
