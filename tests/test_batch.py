"""Batch engine: a trial of the vectorised run is the scalar run (plant, encoders, ControlLoop) to 1e-9."""

import dataclasses

import numpy as np
import pytest

from fjm_description.config import PlantConfig
from fjm_description.xp import SCALAR
from fjm_sim.disturbance import Constant
from fjm_sim.encoder import Encoder
from fjm_sim.plant import Friction, Plant, derivatives
from fjm_controller.batch import CONTROLLERS, Trials, run_distributed, simulate
from fjm_controller.estimator import KalmanObserver
from fjm_controller.experiment import _configs, load_scenario, run_experiment
from fjm_controller.loop import ControlLoop

DT = 0.0025


def test_a_trial_of_the_batch_is_the_scalar_fjm_experiment_run():
    """Nominal case 1 (d = 50 N*m, encoders, Kalman): the batch's trials equal fjm-experiment's run."""
    scalar = run_experiment('paper-step')
    batch = simulate('synergetic', Trials(n=2))
    for i in range(2):
        np.testing.assert_allclose(batch.x1[:, i], scalar.data['x1'], rtol=0, atol=1e-9)
        np.testing.assert_allclose(batch.u[:, i], scalar.data['u'], rtol=0, atol=1e-9)
    # and the run is the real one: it reaches the second setpoint
    assert abs(batch.x1[-1, 0] + np.pi / 2) < 2e-3


class _PlantWithBacklash(Plant):
    """The scalar plant with a dead band of +-play in the spring (what Trials.backlash models)."""

    def __init__(self, *args, play, **kw):
        self.play = play
        super().__init__(*args, **kw)

    def _rhs(self, t, x):
        fr = self.friction.torque(x[3]) if self.friction is not None else 0.0
        return derivatives(SCALAR, x, self._u, self.disturbance_applied(t), self.p, fr, self.play)


def _scalar_perturbed(controller, believed, gains, pid, true, friction, play, offsets, d, delay, duration):
    """The live tick's way: a scalar plant that is not the model, encoders with unknown offsets, ControlLoop."""
    traj = load_scenario('paper-step').trajectory
    plant = _PlantWithBacklash(true, disturbance=Constant(d), friction=friction, substeps=10, play=play)
    link, motor = Encoder.from_config(believed.link_encoder), Encoder.from_config(believed.motor_encoder)
    made = CONTROLLERS[controller](believed, gains, pid)       # same gains as the batch's loop
    loop = ControlLoop(believed, made.gains, controller=made.controller, pid=pid)
    measure = lambda x: (link.measure(x[0] - offsets[0]), motor.measure(x[2] - offsets[1]))  # noqa: E731
    loop.reset(*measure(plant.x))
    n = int(round(duration / DT))
    x1, u, prev = np.empty(n + 1), np.empty(n + 1), 0.0
    for k in range(n + 1):
        x1[k] = plant.x[0]
        out = loop.step(*measure(plant.x), traj.sample(k * DT), DT)
        assert not out.fault
        u[k] = out.u
        if k < n:
            plant.step(prev if delay else out.u, DT)
        prev = out.u
    return x1, u


@pytest.mark.parametrize('controller', ['synergetic-printed', 'pid', 'lqr'])
def test_a_perturbed_trial_is_the_scalar_loop_on_the_same_wrong_plant(controller):
    """Model errors, friction, backlash, encoder offsets, a one-sample delay: trial 0 of a batch equals the
    scalar run of that plant; trial 1 (another plant, another first count) runs beside it unaffected."""
    believed, gains, pid, _ = _configs({}, 'test')
    link_res = believed.link_encoder.resolution
    true = dataclasses.replace(believed, m=believed.m * 1.15, k=believed.k * 0.85, J=believed.J * 1.1,
                               I=believed.I * 0.9, l=believed.l * 1.05, N=believed.N * 0.92)
    trials = Trials(n=2, m_scale=[1.15, 1.0], k_scale=[0.85, 1.0], J_scale=[1.1, 1.0], I_scale=[0.9, 1.0],
                    l_scale=[1.05, 1.0], N_scale=[0.92, 1.0], coulomb=[0.4, 0.0], viscous=[0.1, 0.0],
                    v_eps=0.01, backlash=[2 * link_res, 0.0], link_offset=[1.3 * link_res, -0.7 * link_res],
                    motor_offset=[0.0, 0.0], d_const=[30.0, 50.0], delay=[True, False])
    duration = 6.0      # both steps (the second at 5 s)
    batch = simulate(controller, trials, plant=believed, gains=gains, pid=pid, duration=duration)
    x1, u = _scalar_perturbed(controller, believed, gains, pid, true, Friction(0.4, 0.1, 0.01), link_res,
                              (1.3 * link_res, 0.0), 30.0, True, duration)
    np.testing.assert_allclose(batch.x1[:, 0], x1, rtol=0, atol=1e-9)
    np.testing.assert_allclose(batch.u[:, 0], u, rtol=0, atol=1e-9)
    assert np.max(np.abs(batch.x1[:, 0] - batch.x1[:, 1])) > 1e-3     # the other trial is another run


def test_observer_matrices_over_trials_are_the_scalar_ones():
    """Under jitter each trial's period gets the matrices the live observer uses for that period."""
    obs = KalmanObserver(PlantConfig())
    dt = np.array([0.0025, 0.00231, 0.00274, 0.0025])
    Phi, Gam = obs.models(dt)
    for i, d in enumerate(dt):
        p, g = obs._model(d)
        np.testing.assert_array_equal(Phi[:, :, i], np.array(p))
        np.testing.assert_array_equal(Gam[:, :, i], np.array(g))


def test_a_jittered_delayed_batch_still_settles_case_1():
    """Period jitter of +-10 % and a one-sample delay on the nominal plant: both steps still settle
    near the nominal settling time (the law does not need an exact period)."""
    from fjm_controller.montecarlo import trial_metrics
    res = simulate('synergetic', Trials(n=2, jitter=0.2, delay=[False, True]), substeps=2, duration=6.0)
    m = trial_metrics(res)
    assert m['settled'].all()
    assert np.all(m['ts'] < 0.6)
    # the tick instants really jitter, within +-10 % of T
    dt = np.diff(res.t, axis=0)
    assert dt.std() > 0.02 * DT and np.all(np.abs(dt - DT) <= 0.2 * DT + 1e-12)


def test_chunks_on_a_dask_local_cluster_give_the_in_process_result():
    """A sweep split into chunks on a 2-worker dask LocalCluster (threads) returns the same trials in order."""
    pytest.importorskip('dask.distributed')
    trials = Trials(n=4, d_const=[0.0, 20.0, 40.0, 50.0], N_scale=[0.8, 0.9, 1.1, 1.2])
    local = simulate('pid', trials, duration=0.3, substeps=1)
    dist = run_distributed('pid', trials, chunk_size=2, workers=2, processes=False, duration=0.3, substeps=1)
    np.testing.assert_array_equal(dist.x1, local.x1)
    np.testing.assert_array_equal(dist.u, local.u)
    np.testing.assert_array_equal(dist.trials.column('d_const'), trials.column('d_const'))
