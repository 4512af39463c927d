"""The nine questions an independent MCU implementation had to guess, answered in fjm_bridge/PROTOCOL.md.

Host-side answers are checked here against the link state machine (no ROS, no I/O); the MCU-side
ones (2: first COMMAND after a boot, 3: no ERROR 6 at boot, 7: a code's first ERROR at the next tick)
are C unit tests in fjm_bridge/firmware/tests/test_fw.c (test_fw_boot_answers), run by
tests/test_bridge_firmware.py. Expected values come from outside the code under test: C's lround,
the encoder geometry, plain arithmetic on the counts sent.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import math
import random

import pytest

from fjm_bridge import protocol as p
from fjm_bridge.link import Link

PERIOD = 0.0025
RES = 2 * math.pi / 4000


class Mcu:
    """STATE frames of a link turning at a constant speed, on the MCU clock of one boot."""

    def __init__(self, boot_counter=1, t0_us=0, link_cpr=4000, **hello):
        hello = {'state_period_us': 2500, **hello}
        self.hello = p.Hello(boot_counter=boot_counter, link_cpr=link_cpr, motor_cpr=16896, **hello)
        self.seq = 0
        self.t_us = t0_us
        self.counts = 0.0    # exact position in this boot's counts

    def state(self, counts_per_tick=0.0) -> bytes:
        self.counts += counts_per_tick
        s = p.State(boot=self.hello.boot_counter & 0xFF, seq=self.seq & 0xFFFF, t_us=self.t_us & 0xFFFFFFFF,
                    link_counts=math.floor(self.counts + 0.5), motor_counts=0, flags=p.FLAG_ENABLED)
        self.seq += 1
        self.t_us += 2500
        return p.encode(s)


def feed(link, mcu, n, t, counts_per_tick=0.0):
    out = []
    for _ in range(n):
        t += PERIOD
        out += link.on_bytes(mcu.state(counts_per_tick), t)[0]
    return out, t


def connect(link, mcu, t):
    link.on_connect(t)
    link.on_bytes(p.encode(mcu.hello), t)


# 1 ------------------------------------------------------------------------------------------
def test_1_volts_become_the_nearest_millivolt_halves_away_from_zero_as_c_lround():
    libm = ctypes.CDLL(ctypes.util.find_library('m'))
    libm.lround.restype = ctypes.c_long
    libm.lround.argtypes = [ctypes.c_double]
    rng = random.Random(8)
    halves = [(2 * n + 1) / 2 / 1000 for n in range(-40, 40)]      # products that are exactly n + 0.5
    halves = [v for v in halves if (v * 1000) % 1 == 0.5]
    assert len(halves) > 20
    values = halves + [rng.uniform(-12, 12) for _ in range(2000)] + [0.0, -0.0, 11.9999, -11.9996]
    for v in values:
        cmd = p.Command.from_volts(1, v, True, 12.0)
        assert cmd.u_mv == libm.lround(v * 1000.0), v
    assert p.Command.from_volts(1, 0.0025, True, 12.0).u_mv == 3      # Python's round() gave 2
    assert p.Command.from_volts(1, -0.0025, True, 12.0).u_mv == -3
    assert p.Command.from_volts(1, 12.3, True, 12.0).u_mv == 12000    # clamped first, then rounded


# 4 ------------------------------------------------------------------------------------------
def test_4_mcu_time_restarts_at_a_reset_and_the_freshness_reference_with_it():
    link = Link()
    old = Mcu(boot_counter=1, t0_us=3_000_000_000)   # 50 min into the old boot
    connect(link, old, 0.0)
    before, t = feed(link, old, 40, 0.0)
    assert len(before) == 39
    new = Mcu(boot_counter=2, t0_us=0)               # the timer restarts at 0
    link.on_bytes(p.encode(new.hello), t + 0.02)
    after, t = feed(link, new, 40, t + 0.02)
    # had the reference of the old clock been kept, every frame would be 3000 s "late"
    assert len(after) == 39 and link.stats.late_frames == 0
    assert after[0].mcu_time == pytest.approx(0.0025)
    assert link.stats.resets == 1


# 5 ------------------------------------------------------------------------------------------
def test_5_continue_carries_the_motion_of_a_refused_boot_over_in_its_own_scale():
    link = Link()                                    # on_reset = continue
    a = Mcu(boot_counter=1)
    connect(link, a, 0.0)
    _, t = feed(link, a, 100, 0.0, counts_per_tick=10.0)             # +1000 counts of 4000/rev
    refused = Mcu(boot_counter=2, link_cpr=2000)     # a wrong build: refused (2000 counts/rev)
    link.on_bytes(p.encode(refused.hello), t)
    none, t = feed(link, refused, 100, t, counts_per_tick=5.0)      # +500 counts of 2000/rev
    assert none == [] and 'link encoder' in link.incompatible
    good = Mcu(boot_counter=3)
    link.on_bytes(p.encode(good.hello), t)
    after, t = feed(link, good, 10, t, counts_per_tick=10.0)
    # a quarter turn in the first boot, another in the refused one, 10 counts per tick since
    truth = 1000 * RES + 500 * 2 * math.pi / 2000 + 20 * RES
    assert after[0].link_angle == pytest.approx(truth)
    assert link.stats.resets == 2


def test_5_a_boot_of_another_protocol_version_cannot_be_read_and_its_motion_is_not_invented():
    link = Link()
    a = Mcu(boot_counter=1)
    connect(link, a, 0.0)
    _, t = feed(link, a, 100, 0.0, counts_per_tick=10.0)
    other = Mcu(boot_counter=2, version=2)
    link.on_bytes(p.encode(other.hello), t)
    _, t = feed(link, other, 50, t, counts_per_tick=10.0)
    good = Mcu(boot_counter=3)
    link.on_bytes(p.encode(good.hello), t)
    after, _ = feed(link, good, 3, t)
    assert after[0].link_angle == pytest.approx(1000 * RES)    # the last readable boot's counts


# 6 ------------------------------------------------------------------------------------------
@pytest.mark.parametrize('field,value,needle', [
    ('state_period_us', 0, 'state period'), ('state_period_us', 50, 'state period'),
    ('state_period_us', 60000, 'state period'), ('watchdog_ms', 0, 'watchdog'),
    ('watchdog_ms', 5000, 'watchdog'), ('u_max_mv', 0, 'clamp')])
def test_6_hello_timing_and_clamp_out_of_range_refuse_the_mcu(field, value, needle):
    link = Link()
    mcu = Mcu(**{field: value})
    connect(link, mcu, 0.0)
    samples, t = feed(link, mcu, 20, 0.0)
    assert samples == []
    assert p.decode(link.command(3.0, t)[:-1]).enable is False
    level, msg, _ = link.report(t)
    assert level == 2 and needle in msg


def test_6_a_lower_mcu_clamp_is_accepted_and_reported():
    link = Link()
    mcu = Mcu(u_max_mv=6000)
    connect(link, mcu, 0.0)
    samples, t = feed(link, mcu, 20, 0.0)
    assert len(samples) == 19
    level, msg, values = link.report(t)
    assert level == 1 and '6 V' in msg and values['mcu_u_max_mv'] == 6000
    assert p.decode(link.command(3.0, t)[:-1]).enable is True
    ok = Link()
    connect(ok, Mcu(u_max_mv=20000), 0.0)            # a higher one: the host's own clamp rules
    assert ok.mcu_warning == ''


# 8 ------------------------------------------------------------------------------------------
def test_8_a_reopened_port_publishes_nothing_until_a_fresh_hello_of_the_same_boot():
    link = Link()
    mcu = Mcu()
    connect(link, mcu, 0.0)
    _, t = feed(link, mcu, 20, 0.0, counts_per_tick=3.0)
    link.on_disconnect(t)
    feed(link, mcu, 40, t)                           # the MCU runs on; nobody listens
    out = link.on_connect(t + 0.1)
    assert p.HelloRequest() in [p.decode(f[:-1]) for f in out]
    samples, t = feed(link, mcu, 20, t + 0.1, counts_per_tick=3.0)
    assert samples == [] and link.stats.unannounced == 20
    link.on_bytes(p.encode(mcu.hello), t)            # same boot counter: not a reset
    samples, t = feed(link, mcu, 3, t, counts_per_tick=3.0)
    assert len(samples) == 2 and link.stats.resets == 0
    assert samples[-1].link_angle == pytest.approx(math.floor(mcu.counts + 0.5) * RES)


# 9 ------------------------------------------------------------------------------------------
@pytest.mark.parametrize('event', ['reopen', 'reset'])
def test_9_the_velocity_after_a_reopen_or_reset_is_never_the_made_up_zero(event):
    speed = 7.5                                       # rad/s, the case the check found
    per_tick = speed * PERIOD / RES
    link = Link()
    mcu = Mcu()
    connect(link, mcu, 0.0)
    _, t = feed(link, mcu, 50, 0.0, counts_per_tick=per_tick)
    if event == 'reopen':
        link.on_disconnect(t)
        link.on_connect(t + 0.1)
    else:
        mcu = Mcu(boot_counter=2)
    link.on_bytes(p.encode(mcu.hello), t + 0.1)
    after, _ = feed(link, mcu, 12, t + 0.1, counts_per_tick=per_tick)
    assert len(after) == 11
    # a difference over k periods of rounded counts is off by at most 1 count / (k periods)
    for k, s in enumerate(after, start=1):
        assert abs(s.link_velocity - speed) <= RES / (min(k, 8) * PERIOD) + 1e-9, (k, s.link_velocity)


# the refused chunks are in the spec itself ----------------------------------------------------
def test_protocol_md_lists_the_refused_chunks_of_the_shared_vectors_and_the_codec_refuses_them():
    from pathlib import Path
    root = Path(__file__).resolve().parent.parent / 'fjm_bridge'
    spec = (root / 'PROTOCOL.md').read_text().split('### Chunks a receiver must refuse')[1].split('More in')[0]
    rows = [line.split('|')[1:4] for line in spec.splitlines() if line.startswith('| `')]
    listed = {bytes.fromhex(c.strip(' `').replace(' ', '')): err.split()[0]
              for c, _, err in rows if '…' not in c}
    vectors = {}
    for line in (root / 'firmware' / 'vectors' / 'frames.txt').read_text().splitlines():
        if line.startswith('BAD '):
            _, _, chunk, kind = line.split()
            vectors[bytes.fromhex(chunk)] = kind
    short = {c: k for c, k in vectors.items() if len(c) <= 64}
    assert listed == short and len(rows) == len(vectors)
    for chunk, kind in listed.items():
        with pytest.raises(p.ProtocolError) as exc:
            p.decode(chunk)
        assert exc.value.kind == kind
