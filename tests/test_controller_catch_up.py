"""The controller node after a stall of its own: it steps on the newest sample, not the oldest of the backlog.

In-process, on a fake clock: the node is built but not spun; the test calls its sample callback
and its tick in the order the EventsExecutor ran them after a SIGSTOP of the controller 44-45 ms
long, 50 ms into case 1's move. There the late tick came after the first of the samples that had
queued up in DDS (taken 45 ms before) and stepped on it, over the stall's wall time: the observer
ran ~45 ms ahead of the link, the reference jumped onto the wall clock, and the loop overshot
237-279 % into a latched motor over-speed (2 of 23 freezes of 30-49 ms, ``fjm-run`` on the sim).

Independent facts: which sample is the newest (the test made them), and the stall's length.
"""

from __future__ import annotations

import math

import pytest

pytest.importorskip('rclpy')

import rclpy  # noqa: E402
from builtin_interfaces.msg import Time  # noqa: E402
from fjm_controller import controller_node  # noqa: E402
from fjm_description.ros_common import joint_state_msg  # noqa: E402
from nodeproc import CONFIG  # noqa: E402

PERIOD_NS = 2_500_000
T0 = 10 ** 12                       # ns: the monotonic clock at sample 0
WALL0 = 1.8e9                       # s: the wall clock (stamps) at monotonic 0


class FakeTime:
    """``time`` for the node module: monotonic and wall clock moved by the test only."""

    def __init__(self):
        self.ns = T0

    def monotonic_ns(self) -> int:
        return self.ns

    def time(self) -> float:
        return WALL0 + self.ns * 1e-9


@pytest.fixture
def node(monkeypatch):
    clock = FakeTime()
    monkeypatch.setattr(controller_node, 'time', clock)
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    args = ['--ros-args', '--params-file', str(CONFIG / 'plant.yaml'), '--params-file',
            str(CONFIG / 'synergetic.yaml'), '-p', 'phase_lock:=false']
    n = controller_node.SynergeticNode(context=ctx, cli_args=args)
    steps = []
    step = n.loop.step

    def recording_step(y1, y3, reference, dt, **kw):
        steps.append((clock.ns, y1, dt))
        return step(y1, y3, reference, dt, **kw)
    n.loop.step = recording_step
    try:
        yield n, clock, steps
    finally:
        n.destroy_node()
        rclpy.shutdown(context=ctx)


def _sample(n, k: int, link: float, age_ns: int = 300_000) -> None:
    """Sample number ``k``, stamped ``age_ns`` before k periods (its receipt in the steady runs), received now."""
    taken = k * PERIOD_NS + T0 - age_ns
    stamp = WALL0 + taken * 1e-9
    t = Time(sec=int(stamp), nanosec=int(round((stamp - int(stamp)) * 1e9)))
    n._on_joint_state(joint_state_msg(t, link, link, 0.0, 0.0))


def _run_steady(n, clock, k0: int, k1: int, link=lambda k: 0.0, age_ns: int = 300_000) -> None:
    """Samples k0..k1-1 at 400 Hz, each received ``age_ns`` after it was taken, and a tick 0.25 ms after each."""
    for k in range(k0, k1):
        clock.ns = T0 + k * PERIOD_NS
        _sample(n, k, link(k), age_ns)
        clock.ns += 250_000
        n._tick()


def test_after_a_stall_the_first_step_takes_the_newest_sample_of_the_backlog(node):
    n, clock, steps = node
    moving = lambda k: 1e-3 * max(k - 200, 0)       # noqa: E731  (rad: the link moves from sample 200 on)
    _run_steady(n, clock, 0, 220, moving)
    assert n.enabled, 'the controller did not start driving'
    steps.clear()
    # the controller is stopped 45 ms right after the tick of sample 219; samples 220..237 are
    # taken meanwhile and queue up. It resumes: the first of them is taken in, then the late tick
    # runs, then the rest of the backlog, 20 us apart
    resume = T0 + 219 * PERIOD_NS + 250_000 + 45_000_000
    clock.ns = resume
    _sample(n, 220, moving(220))
    clock.ns += 20_000
    n._tick()
    for k in range(221, 238):
        clock.ns += 20_000
        _sample(n, k, moving(k))
    clock.ns = T0 + 238 * PERIOD_NS + 250_000
    n._tick()
    assert steps, 'no step after the stall'
    _, y1, dt = steps[0]
    # a sample taken within two periods of the resume (236 or 237), not the oldest (220, taken
    # 45 ms before), and a step over the samples' own spacing since the last one used (219)
    k = round(y1 / 1e-3) + 200
    assert k >= 236, f'stepped on sample {k} (link at {y1:.3f} rad), taken {(237 - k) * 2.5:.1f} ms before the newest'
    assert dt == pytest.approx((k - 219) * PERIOD_NS * 1e-9, abs=1e-6)
    assert n.enabled and not n.fault
    # and the steady stream after it is stepped on at every tick again, none held
    steps.clear()
    held = n.held_ticks
    _run_steady(n, clock, 239, 260, moving)
    assert len(steps) == 21 and n.held_ticks == held, (len(steps), n.held_ticks - held)


def test_a_publisher_always_a_few_periods_late_is_not_waited_for_after_a_stall(node):
    """Samples stamped 4 periods before they arrive (another clock a little behind, or a slow
    link): after a stall the node waits a few periods at most, then steps on what it has."""
    n, clock, steps = node
    late = 4 * PERIOD_NS
    _run_steady(n, clock, 0, 200, age_ns=late)
    assert n.enabled
    clock.ns = T0 + 199 * PERIOD_NS + 250_000 + 30_000_000    # a 30 ms stall
    n._tick()
    steps.clear()
    _run_steady(n, clock, 212, 300, age_ns=late)
    stepped = {round((ns - T0 - 250_000) / PERIOD_NS) for ns, _, _ in steps}
    missing = sorted(set(range(212, 300)) - stepped)
    assert len(missing) <= controller_node.CATCH_UP_PERIODS + 1, f'{len(missing)} ticks without a step: {missing}'
    assert all(math.isfinite(dt) and dt < 0.05 for _, _, dt in steps)
