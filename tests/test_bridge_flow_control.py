"""Flow control of the serial link (fjm_bridge.link.Link; PROTOCOL.md, "Flow control"), without ROS.

Through QEMU beside a busy machine, the MCU's USART took the host's bytes late while its STATE
frames still came on time: commands were applied 30-167 ms after their samples, one per tick in
the order they were written, and case 1 ran away into a latched ``limit`` fault (15 of 18 runs on
21 Dec). The host now keeps at most ``max_in_flight`` COMMANDs unacknowledged, so a held-up line
carries the newest command when it moves again. The independent facts here: the MCU's own record
of which COMMAND it applied when, and the same move with flow control off.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from fjm_bridge import protocol as p
from fjm_bridge.link import Link, LinkConfig
from fjm_controller.experiment import _configs
from fjm_controller.loop import ControlLoop
from fjm_controller.trajectories import paper_case1
from fjm_sim.encoder import Encoder
from fjm_sim.plant import Plant

T = 0.0025                      # s, the MCU's state period


class LineMcu:
    """An MCU behind a line that can be held up: bytes written at t reach it at ``deliver(t)``, in order.

    It applies each valid COMMAND when its last byte arrives and acknowledges it in the next STATE
    (``cmd_seq``), as fjm_fw does; ``applied`` records (MCU time, seq, V).
    """

    def __init__(self, holds=(), base=0.0005, ack=True, rate=math.inf):
        self.holds, self.base, self.ack, self.rate = list(holds), base, ack, rate
        self.queue: list = []           # (arrival time, bytes)
        self.decoder = p.Decoder(accept=p.HOST_TO_MCU)
        self.u, self.seq, self.state_seq = 0.0, 0, 0
        self.applied: list = []

    def deliver(self, t: float, size: int) -> float:
        # FIFO at ``rate`` bytes/s: never before an earlier byte; nothing moves while held up
        t = max(t + self.base, self.queue[-1][0] + size / self.rate if self.queue else -math.inf)
        for a, b in self.holds:
            if a <= t < b:
                t = b
        return t

    def write(self, t: float, data: bytes) -> None:
        if data:
            self.queue.append((self.deliver(t, len(data)), data))

    def run_to(self, t: float, on_apply=None) -> None:
        """Take every byte that arrived by ``t``; ``on_apply(t_arrival)`` before each command acts."""
        while self.queue and self.queue[0][0] <= t:
            at, data = self.queue.pop(0)
            for msg in self.decoder.feed(data):
                if isinstance(msg, p.Command):
                    if on_apply is not None:
                        on_apply(at)
                    self.u = msg.voltage if msg.flags & p.CMD_ENABLE else 0.0
                    self.seq = msg.seq
                    self.applied.append((at, msg.seq, self.u))

    def state(self, t: float, link_counts: int = 0, motor_counts: int = 0) -> bytes:
        self.state_seq += 1
        return p.encode(p.State(boot=1, seq=self.state_seq & 0xFFFF, t_us=int(round(t * 1e6)),
                                link_counts=link_counts, motor_counts=motor_counts,
                                cmd_seq=self.seq if self.ack else 0, u_mv=p.volts_to_mv(self.u),
                                flags=p.FLAG_ENABLED))


def _started(mcu: LineMcu, cfg: LinkConfig | None = None) -> Link:
    link = Link(cfg or LinkConfig())
    mcu.write(0.0, b''.join(link.on_connect(0.0)))
    link.on_bytes(p.encode(p.Hello(boot_counter=1, link_cpr=4000, motor_cpr=16896,
                                   state_period_us=int(T * 1e6))), 0.0)
    return link


def _ramp(mcu: LineMcu, link: Link, seconds: float, volts=lambda k: 0.001 * k):
    """A STATE every T, read 0.2 ms later, and a new command at once (from the third STATE: the
    link is healthy from the second); returns the commands sent (V)."""
    sent = []
    for k in range(1, 3):
        mcu.run_to(k * T)
        link.on_bytes(mcu.state(k * T), k * T + 0.0002)
    for k in range(3, int(round(seconds / T)) + 1):
        t = k * T
        mcu.run_to(t)
        samples, out = link.on_bytes(mcu.state(t), t + 0.0002)
        mcu.write(t + 0.0002, b''.join(out))
        u = volts(k)
        mcu.write(t + 0.0002, link.command(u, t + 0.0002))
        sent.append(u)
        for frame in link.poll(t + 0.0012):
            mcu.write(t + 0.0012, frame)
    mcu.run_to(math.inf)
    return sent


def test_a_line_that_keeps_up_gets_every_command_at_once():
    mcu = LineMcu()
    link = _started(mcu)
    sent = _ramp(mcu, link, 1.0)
    applied = [u for _, _, u in mcu.applied if u]
    assert applied == pytest.approx(sent, abs=0.0005)         # every command, in order (mV rounding)
    assert link.stats.commands_held == 0 and link.stats.commands_forwarded == len(sent)


def test_a_held_up_line_carries_the_newest_command_not_a_queue_of_old_ones():
    mcu = LineMcu(holds=[(0.2, 0.235)])
    link = _started(mcu)
    sent = _ramp(mcu, link, 0.4)
    late = [(at, u) for at, _, u in mcu.applied if at >= 0.235]
    # at the hold-up's end: the max_in_flight commands already on the line, then the newest one
    first_after = [u for at, u in late if at == pytest.approx(0.235)]
    assert len(first_after) <= LinkConfig().max_in_flight + 1
    newest = sent[int(0.235 / T) - 3]
    assert late[len(first_after)][1] == pytest.approx(newest, abs=0.0015), (late[:6], newest)
    # no command older than 2 periods after that, and the MCU saw no seq gap
    ages = [at - T * (round(u / 0.001)) for at, u in late[len(first_after):]]
    assert max(ages) < 2 * T + 0.001
    seqs = [s for _, s, _ in mcu.applied]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
    assert link.stats.commands_held > 0 and link.stats.commands_superseded > 0


def test_without_acknowledgements_the_line_still_gets_a_command_every_in_flight_timeout():
    """An MCU whose STATE reports an old cmd_seq (its RX held up for good): the host still writes,
    so the MCU's 50 ms watchdog is never starved by the host's flow control."""
    mcu = LineMcu(holds=[(0.1, 10.0)])
    link = _started(mcu)
    times = []
    for k in range(1, 200):
        t = k * T
        link.on_bytes(mcu.state(t), t)
        if link.command(1.0, t):
            times.append(t)
        if link.poll(t + 0.001):
            times.append(t + 0.001)
    gaps = np.diff([t for t in times if t > 0.15])
    assert gaps.max() <= LinkConfig().in_flight_timeout + T + 1e-9


def test_an_mcu_that_does_not_fill_in_cmd_seq_is_not_flow_controlled():
    mcu = LineMcu(ack=False)
    link = _started(mcu)
    sent = _ramp(mcu, link, 0.5)
    assert link.in_flight() is None and link.stats.commands_held == 0
    assert len([1 for _, _, u in mcu.applied if u]) == len(sent)


def test_a_held_command_never_goes_out_once_the_host_watchdog_took_over():
    mcu = LineMcu(holds=[(0.009, 10.0)])
    cfg = LinkConfig()
    link = _started(mcu, cfg)
    for k in range(1, 9):            # STATEs flow; from 9 ms the acks stay where they were
        t = k * T
        mcu.run_to(t)
        link.on_bytes(mcu.state(t), t)
        mcu.write(t, link.command(5.0, t))
    assert link.stats.commands_held > 0
    # the controller goes silent: past command_timeout the host disables; the held 5 V stays held
    t = 8 * T + cfg.command_timeout + 0.001
    frames = link.poll(t)
    cmds = [p.decode(f[:-1]) for f in frames if f]
    assert cmds and all(not (c.flags & p.CMD_ENABLE) for c in cmds if isinstance(c, p.Command))
    later = link.poll(t + cfg.in_flight_timeout + 0.001) + link.on_bytes(mcu.state(t + 0.03), t + 0.03)[1]
    assert all(not (p.decode(f[:-1]).flags & p.CMD_ENABLE) for f in later
               if f and isinstance(p.decode(f[:-1]), p.Command))


# -- the loop it protects: case 1 through a line held up as QEMU's was ---------------------------
def _case1_through_a_held_up_line(max_in_flight: int, seed: int) -> tuple:
    """Case 1's first move (d = 50 N*m, encoders, the Kalman loop): the MCU samples every T and its
    STATE is read 0.3 ms later, the loop's command is written at once; the line delivers in 3 ms
    (as through QEMU, p50) at 6000 bytes/s (1.5 times what 400 commands/s need: QEMU's USART takes a
    byte per guest interrupt), and at 5 random moments a second it is held up for 10-35 ms.
    Returns P.O. (%)."""
    rng = np.random.default_rng(seed)
    holds, t = [], 0.02
    while t < 1.2:
        t += rng.exponential(0.2)
        n = rng.uniform(0.010, 0.035)
        holds.append((t, t + n))
        t += n
    plant_cfg, gains, _, _ = _configs({}, 'test')
    plant = Plant(plant_cfg, [0.0, 0.0, 0.0, 0.0], disturbance=lambda t: 50.0)
    enc_l, enc_m = Encoder.from_config(plant_cfg.link_encoder), Encoder.from_config(plant_cfg.motor_encoder)
    loop = ControlLoop(plant_cfg, gains, estimator='kalman')
    loop.reset(0.0, 0.0)
    traj = paper_case1()
    mcu = LineMcu(holds, base=0.003, rate=6000.0)
    link = _started(mcu, LinkConfig(max_in_flight=max_in_flight))
    t_plant, peak = 0.0, -math.inf

    def advance(to):            # the plant runs on the voltage the MCU applies
        nonlocal t_plant
        if to > t_plant:
            plant.step(mcu.u, to - t_plant)
            t_plant = to

    for k in range(1, int(1.2 / T)):
        s = k * T
        mcu.run_to(s, on_apply=advance)
        advance(s)
        peak = max(peak, plant.x[0])
        frame = mcu.state(s, enc_l.counts(plant.x[0]), enc_m.counts(plant.x[2]))
        rx = s + 0.0003
        samples, out = link.on_bytes(frame, rx)
        mcu.write(rx, b''.join(out))
        if not samples:
            continue
        x = samples[-1]
        res = loop.step(x.link_angle, x.motor_angle, traj.sample(s), T)
        assert not res.fault
        mcu.write(rx, link.command(res.u, rx))
        for f in link.poll(rx + 0.001):
            mcu.write(rx + 0.001, f)
    return 100.0 * (peak - math.pi / 2) / (math.pi / 2)


def test_case1_through_a_held_up_line_stays_near_the_floors_with_flow_control():
    """Ten seeds of hold-ups. Without flow control (max_in_flight 0: the line queues every
    command) 3 of them ran away (75-750 % overshoot, commands applied up to 62 ms late); with it
    the worst was 2.2 % (seed 7: hold-ups back to back, 61 ms) and the other nine under 1 %
    (0.41 % when nothing holds the line up)."""
    queued = [_case1_through_a_held_up_line(0, seed) for seed in range(10)]
    flow = [_case1_through_a_held_up_line(LinkConfig().max_in_flight, seed) for seed in range(10)]
    assert sum(po > 50.0 for po in queued) >= 2, queued          # what the queue does
    assert max(flow) < 2.5 and sum(po < 1.0 for po in flow) >= 9, flow
