"""The host side of the link (fjm_bridge.link.Link) without ROS: what gets published, what reaches the motor.

A fake MCU (the protocol.py encoder) feeds the Link; the tests check the
rules a user of the bridge relies on: only announced, valid, plausible,
fresh frames become /joint_states; a controller command reaches the motor
clamped and only while the link is healthy; otherwise 0 V and disable.
"""

from __future__ import annotations

import random

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fjm_bridge import protocol as p
from fjm_bridge.link import Link, LinkConfig
from fjm_sim.encoder import DifferenceVelocity, Encoder

PERIOD = 0.0025


class FakeMcu:
    """Frames an MCU would send: a HELLO, then STATE every PERIOD of a smooth motion."""

    def __init__(self, boot_counter=1, link_cpr=4000, motor_cpr=16896, version=p.PROTOCOL_VERSION):
        self.hello = p.Hello(version=version, boot_counter=boot_counter, link_cpr=link_cpr,
                             motor_cpr=motor_cpr, state_period_us=int(PERIOD * 1e6))
        self.seq = 0
        self.t_us = 0
        self.link = 0
        self.motor = 0
        self.sent: list = []

    def hello_frame(self) -> bytes:
        return p.encode(self.hello)

    def state(self, dlink=3, dmotor=-7, flags=p.FLAG_ENABLED, u_mv=1500) -> p.State:
        self.link += dlink
        self.motor += dmotor
        s = p.State(boot=self.hello.boot_counter & 0xFF, seq=self.seq & 0xFFFF, t_us=self.t_us & 0xFFFFFFFF,
                    link_counts=self.link, motor_counts=self.motor, cmd_seq=0, u_mv=u_mv, flags=flags)
        self.seq += 1
        self.t_us += int(PERIOD * 1e6)
        self.sent.append(s)
        return s

    def reset(self):
        """Counters restart at 0 where the joints are, a new boot counter."""
        self.hello = p.Hello(boot_counter=self.hello.boot_counter + 1, link_cpr=self.hello.link_cpr,
                             motor_cpr=self.hello.motor_cpr, state_period_us=self.hello.state_period_us)
        self.seq = 0
        self.t_us = 0
        self.link = 0
        self.motor = 0


def started(cfg=None, mcu=None, now=0.0):
    link = Link(cfg or LinkConfig())
    mcu = mcu or FakeMcu()
    link.on_connect(now)
    link.on_bytes(mcu.hello_frame(), now)
    return link, mcu


def run(link, mcu, n, t0, **kw):
    """Deliver n STATE frames on time from host time t0; returns (samples, host time after)."""
    out = []
    t = t0
    for _ in range(n):
        t += PERIOD
        samples, _ = link.on_bytes(p.encode(mcu.state(**kw)), t)
        out += samples
    return out, t


def decode_cmd(frame: bytes) -> p.Command:
    return p.decode(frame[:-1])


# -- publishing ------------------------------------------------------------------------------

def test_nothing_is_published_before_the_hello_of_the_boot():
    link = Link()
    out = link.on_connect(0.0)
    assert [type(p.decode(f[:-1])) for f in out] == [p.HelloRequest, p.Command]
    mcu = FakeMcu()
    samples, out = link.on_bytes(p.encode(mcu.state()), 0.001)
    assert samples == [] and out == []                # asked already, not again within hello_retry
    samples, out = link.on_bytes(p.encode(mcu.state()), 0.2)
    assert samples == []
    assert [type(p.decode(f[:-1])) for f in out] == [p.HelloRequest]
    link.on_bytes(mcu.hello_frame(), 0.2)
    samples, _ = link.on_bytes(p.encode(mcu.state()), 0.2025)
    assert samples == []                              # the first of the boot starts the velocity
    samples, _ = link.on_bytes(p.encode(mcu.state()), 0.205)
    assert len(samples) == 1


def test_published_angles_are_the_encoder_angles_and_velocity_the_difference_estimate():
    lenc = Encoder(4000, direction=-1, offset=0.3)
    menc = Encoder(16896, direction=1, offset=-0.1)
    link, mcu = started(LinkConfig(link_encoder=lenc, motor_encoder=menc, velocity_window=4))
    samples, _ = run(link, mcu, 20, 0.0, dlink=5, dmotor=11)
    ref = DifferenceVelocity(4)
    ref.update(lenc.angle(mcu.sent[0].link_counts), mcu.sent[0].t_us * 1e-6)   # the reference, not published
    assert len(samples) == len(mcu.sent) - 1
    for s, sent in zip(samples, mcu.sent[1:]):
        assert s.link_angle == lenc.angle(sent.link_counts)
        assert s.motor_angle == menc.angle(sent.motor_counts)
        assert s.link_velocity == pytest.approx(ref.update(s.link_angle, sent.t_us * 1e-6))
    # 5 counts per 2.5 ms, direction -1: -3.14 rad/s
    assert samples[-1].link_velocity == pytest.approx(-5 * lenc.resolution / PERIOD)


def test_mcu_clock_wrap_is_unwrapped():
    link, mcu = started()
    mcu.t_us = 2 ** 32 - 5000
    samples, _ = run(link, mcu, 6, 0.0)
    times = [s.mcu_time for s in samples]
    assert all(b - a == pytest.approx(PERIOD) for a, b in zip(times, times[1:]))


def test_samples_are_timed_by_the_mcu_clock_not_by_when_the_host_read_them():
    """The host reads each frame 0.05-1.5 ms late (a pty, a USB adapter, its own scheduling); the
    MCU took them 2.5 ms apart. ``sampled`` keeps the MCU's spacing, and is never after the read."""
    link, mcu = started()
    rng = random.Random(3)
    samples = []
    for k in range(1, 801):
        # from 0.1 ms late at best (the fastest delivery) to 1.5 ms
        now = k * PERIOD + 0.0001 + rng.random() * 0.0014
        got, _ = link.on_bytes(p.encode(mcu.state()), now)
        samples += got
    assert len(samples) > 790
    read = [b.received - a.received for a, b in zip(samples, samples[1:])]
    spacing = [b.sampled - a.sampled for a, b in zip(samples, samples[1:])]
    assert max(read) - min(read) > 0.002                                # the reads jitter ...
    late = samples[50:]
    steady = [b.sampled - a.sampled for a, b in zip(late, late[1:])]
    # ... the stamps not, but for a step when a delivery faster than any before comes (30 us here)
    assert max(abs(d - PERIOD) for d in steady) < 5e-5, (min(spacing), max(spacing))
    assert all(s.sampled <= s.received for s in samples)
    assert all(s.received - s.sampled < 0.0016 for s in samples)


def test_sequence_gaps_are_counted_and_do_not_stop_publishing():
    link, mcu = started()
    _, t = run(link, mcu, 5, 0.0)
    mcu.state()
    mcu.state()  # two frames lost on the line
    samples, t = run(link, mcu, 5, t + 2 * PERIOD)
    assert len(samples) == 5
    assert link.stats.seq_gaps == 1 and link.stats.frames_lost == 2


# -- commands --------------------------------------------------------------------------------

def test_commands_are_clamped_to_u_max_while_the_link_is_healthy():
    link, mcu = started(LinkConfig(u_max=10.0))
    _, t = run(link, mcu, 3, 0.0)
    c = decode_cmd(link.command(4.25, t))
    assert (c.u_mv, c.enable) == (4250, True)
    c = decode_cmd(link.command(-50.0, t))
    assert (c.u_mv, c.enable) == (-10000, True)
    assert link.stats.commands_clamped == 1


@pytest.mark.parametrize('bad', [float('nan'), float('inf'), -float('inf'), 'x', None])
def test_a_non_finite_command_sends_zero_volts_disabled(bad):
    link, mcu = started()
    _, t = run(link, mcu, 3, 0.0)
    c = decode_cmd(link.command(bad, t))
    assert (c.u_mv, c.enable) == (0, False)
    assert link.stats.commands_nonfinite == 1


def test_commands_are_blocked_without_fresh_state_frames():
    link, mcu = started(LinkConfig(state_timeout=0.1))
    assert decode_cmd(link.command(3.0, 0.01)).enable is False  # no state yet
    _, t = run(link, mcu, 3, 0.0)
    assert decode_cmd(link.command(3.0, t + 0.05)).enable is True
    c = decode_cmd(link.command(3.0, t + 0.15))  # stale: last frame 150 ms ago
    assert (c.u_mv, c.enable) == (0, False)
    level, msg, values = link.report(t + 0.15)
    assert level == 2 and 'no valid state frame' in msg
    assert values['commands_blocked'] == 2


def test_host_watchdog_disables_after_the_command_timeout_and_keeps_disabling():
    cfg = LinkConfig(command_timeout=0.05, keepalive_period=0.02)
    link, mcu = started(cfg)
    _, t = run(link, mcu, 3, 0.0)
    link.command(5.0, t)
    t_cmd = t
    _, t = run(link, mcu, 16, t)              # 40 ms of state frames, no command
    assert link.poll(t) == []                 # still within the timeout: the MCU keeps the last command
    frames = []
    for _ in range(44):                       # up to 150 ms after the command, a poll every 2.5 ms
        _, t = run(link, mcu, 1, t)
        frames += link.poll(t)
    cmds = [decode_cmd(f) for f in frames]
    assert cmds and all(c.u_mv == 0 and not c.enable for c in cmds)
    assert 4 <= len(cmds) <= 6                # every 20 ms from 50 ms on
    assert t - t_cmd == pytest.approx(0.15)
    assert link.stats.host_watchdog_trips == 1
    level, msg, _ = link.report(t)
    assert level == 1 and 'no motor command' in msg


def test_shutdown_sends_disable():
    link, _ = started()
    data = link.shutdown_frames()
    cmds = p.Decoder(accept=p.HOST_TO_MCU).feed(data)
    assert len(cmds) == 3 and all(c.u_mv == 0 and not c.enable for c in cmds)


# -- resets, reconnects, incompatible MCUs ---------------------------------------------------

@pytest.mark.parametrize('policy', ['continue', 'raw'])
def test_an_mcu_reset_is_detected_reported_and_handled_by_policy(policy):
    link, mcu = started(LinkConfig(on_reset=policy))
    before, t = run(link, mcu, 10, 0.0, dlink=7, dmotor=9)
    mcu.reset()
    link.on_bytes(mcu.hello_frame(), t + 0.02)
    after, t = run(link, mcu, 5, t + 0.02, dlink=7, dmotor=9)
    assert link.stats.resets == 1
    level, msg, values = link.report(t)
    assert level == 1 and 'reset' in msg and values['resets'] == 1 and values['mcu_boot_counter'] == 2
    step = 7 * link.cfg.link_encoder.resolution   # after[0] is the second frame of the new boot
    if policy == 'continue':  # the angle goes on from where it was
        assert after[0].link_angle == pytest.approx(before[-1].link_angle + 2 * step)
    else:                     # the counters' new zero
        assert after[0].link_angle == pytest.approx(2 * step)


def test_a_reset_whose_hello_was_lost_is_found_from_the_state_frames():
    link, mcu = started()
    before, t = run(link, mcu, 10, 0.0)
    mcu.reset()
    samples, out = link.on_bytes(p.encode(mcu.state()), t + 0.02)   # boot tag changed, no HELLO seen
    assert samples == []
    assert [type(p.decode(f[:-1])) for f in out] == [p.HelloRequest]
    assert decode_cmd(link.command(3.0, t + 0.021)).enable is False
    link.on_bytes(mcu.hello_frame(), t + 0.022)                      # the answer
    after, t = run(link, mcu, 3, t + 0.022)
    assert link.stats.resets == 1 and len(after) == 2                # the first one starts the velocity
    assert after[0].link_angle > before[-1].link_angle               # carried over, not back to ~0


def test_reconnect_to_the_same_boot_keeps_the_angles():
    link, mcu = started()
    before, t = run(link, mcu, 10, 0.0)
    link.on_disconnect(t)
    for _ in range(40):   # the MCU runs on while unplugged
        mcu.state()
    link.on_connect(t + 0.1)
    link.on_bytes(mcu.hello_frame(), t + 0.11)
    after, _ = run(link, mcu, 2, t + 0.11)
    assert link.stats.reconnects == 1 and link.stats.resets == 0 and len(after) == 1
    assert after[0].link_angle == link.cfg.link_encoder.angle(mcu.sent[-1].link_counts)


@pytest.mark.parametrize('kw,needle', [({'version': 2}, 'protocol'), ({'link_cpr': 2000}, 'link encoder'),
                                       ({'motor_cpr': 3200}, 'motor encoder')])
def test_an_incompatible_mcu_is_never_published_nor_enabled(kw, needle):
    link, mcu = started(mcu=FakeMcu(**kw))
    samples, t = run(link, mcu, 10, 0.0)
    assert samples == []
    assert decode_cmd(link.command(3.0, t)).enable is False
    level, msg, _ = link.report(t)
    assert level == 2 and needle in msg


def test_mcu_error_reports_show_in_the_diagnostics():
    link, mcu = started()
    _, t = run(link, mcu, 2, 0.0)
    link.on_bytes(p.encode(p.ErrorReport(code=1, count=4, t_us=5000)), t)
    link.on_bytes(p.encode(p.ErrorReport(code=6, count=1, t_us=6000, detail=50000)), t)
    _, _, values = link.report(t)
    assert values['mcu_err_rx_crc'] == 4 and values['mcu_err_watchdog'] == 1
    assert link.stats.mcu_errors == {'rx_crc': 4, 'watchdog': 1}


# -- stale and implausible frames ------------------------------------------------------------

def test_late_frames_are_not_published():
    link, mcu = started(LinkConfig(max_lag=0.02))
    _, t = run(link, mcu, 20, 0.0)
    late = []
    for k in range(10):   # from now on each frame arrives 30 ms later than its time
        late += link.on_bytes(p.encode(mcu.state()), t + (k + 1) * PERIOD + 0.03)[0]
    assert late == []
    assert link.stats.late_frames == 10


def test_an_implausible_jump_is_refused_then_the_stream_is_followed_again():
    link, mcu = started()
    _, t = run(link, mcu, 5, 0.0)
    mcu.link += 100000    # a CRC-valid frame with an impossible encoder step
    samples, t = run(link, mcu, 1, t)
    assert samples == [] and link.stats.implausible == 1
    samples, t = run(link, mcu, 3, t)   # consistent with each other: followed again
    assert len(samples) >= 2
    assert samples[-1].link_angle == link.cfg.link_encoder.angle(mcu.sent[-1].link_counts)


# -- corruption fuzz: zero wrong values ------------------------------------------------------

def _corrupt(stream: bytes, rng: random.Random, rate: float) -> bytes:
    out = bytearray()
    for b in stream:
        r = rng.random()
        if r < rate / 3:
            continue                                   # lost byte
        if r < 2 * rate / 3:
            out.append(b ^ rng.randrange(1, 256))      # changed byte
        elif r < rate:
            out += bytes([b, rng.randrange(256)])      # extra byte
        else:
            out.append(b)
    return bytes(out)


@settings(max_examples=60, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2 ** 32 - 1), rate=st.sampled_from([1e-3, 1e-2, 5e-2, 0.2]),
       resets=st.integers(0, 2))
def test_corrupted_streams_publish_zero_wrong_values(seed, rate, resets):
    rng = random.Random(seed)
    link = Link()
    link.on_connect(0.0)
    mcu = FakeMcu()
    truth = set()
    t = 0.0
    published = []
    for block in range(resets + 1):
        if block:
            mcu.reset()
        frames = [mcu.hello_frame()]
        for i in range(150):
            s = mcu.state(dlink=rng.randint(-20, 20), dmotor=rng.randint(-60, 60))
            frames.append(p.encode(s))
            if i % 25 == 24 or rng.random() < 0.01:   # periodic HELLO, as the firmware sends it
                frames.append(mcu.hello_frame())
        stream = _corrupt(b''.join(frames), rng, rate)
        pos = 0
        while pos < len(stream):
            n = rng.randint(1, 60)
            t += PERIOD * n / 25
            samples, _ = link.on_bytes(stream[pos:pos + n], t)
            published += samples
            pos += n
    for s in mcu.sent:
        truth.add((s.boot, s.seq, s.link_counts, s.motor_counts))
    for smp in published:   # every published frame is one the MCU sent, byte for byte
        st_ = smp.state
        assert (st_.boot, st_.seq, st_.link_counts, st_.motor_counts) in truth
    # and every published angle is the one of that frame's counts (plus the re-base of a reset)
    by_boot: dict = {}
    for smp in published:
        by_boot.setdefault(smp.state.boot, []).append(smp)
    for boot, smps in by_boot.items():
        offsets = {round(s.link_angle / link.cfg.link_encoder.resolution) - s.state.link_counts for s in smps}
        assert len(offsets) == 1, f'boot {boot}: angle not a fixed offset of the counts'
    # and the link is not simply dropping everything: a lost HELLO costs the frames up to the
    # next one (the fake MCU does not answer requests; it repeats HELLO every 25 frames), so
    # the share falls with the rate; at 5e-2 and 0.2 a frame of ~20 bytes is seldom intact, and
    # those cases only show that nothing raises or gets through
    if rate <= 1e-3:
        assert len(published) >= 0.5 * len(mcu.sent)
    elif rate <= 1e-2:
        assert len(published) >= 0.3 * len(mcu.sent)


def test_a_silent_open_port_is_to_be_reopened():
    link, mcu = started(LinkConfig(silence_reopen=1.0))
    _, t = run(link, mcu, 4, 0.0)
    assert not link.should_reopen(t + 0.9)
    assert link.should_reopen(t + 1.1)
    link.on_disconnect(t + 1.1)
    link.on_connect(t + 1.2)
    assert not link.should_reopen(t + 2.0)            # a fresh open gets its own second
    assert link.should_reopen(t + 2.3)
