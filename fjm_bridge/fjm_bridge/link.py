"""The host side of the serial link as a plain state machine (no rclpy, no I/O).

:class:`Link` takes received bytes, controller commands and the passing of
time, and returns what to publish (:class:`Sample`) and which frames to write.
The ``serial_bridge`` node only moves bytes between it, the port and the
topics, so every safety rule lives here and is tested with plain pytest:

* a STATE is published only when it is valid (CRC, type, length), belongs to
  the boot announced by the last HELLO (protocol version and counts/rev
  checked), is plausible against the previous one (sequence, MCU time and
  encoder steps, see :meth:`Link._plausible`) and is fresh (its lag behind the
  best delivery seen so far is at most ``max_lag``);
* a controller command is forwarded, clamped to +-u_max, only while fresh
  STATE frames arrive; otherwise, and for a non-finite value, 0 V and disable
  are sent;
* a controller command is held back while ``max_in_flight`` COMMANDs are on
  their way (written, not yet in a STATE's ``cmd_seq``), a newer one replacing
  it, and goes out when a STATE acknowledges one, or ``in_flight_timeout`` after
  the last write (PROTOCOL.md, "Flow control"): a line that is held up then
  carries the newest command, not a queue of old ones;
* with no controller command for ``command_timeout`` the host sends 0 V,
  disabled, every ``keepalive_period`` (the MCU's own watchdog is the second
  line of defence);
* a HELLO with a new boot counter (or a STATE of another boot) is an MCU
  reset: counted, reported, and a HELLO is requested until it arrives.

Times are host monotonic seconds (``time.monotonic()``).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Optional

from fjm_sim.encoder import DifferenceVelocity, Encoder

from fjm_bridge import protocol as p


@dataclass(frozen=True)
class LinkConfig:
    """What the host knows about the rig (SI units)."""

    link_encoder: Encoder = field(default_factory=lambda: Encoder(4000))
    motor_encoder: Encoder = field(default_factory=lambda: Encoder(16896))
    u_max: float = 12.0                 # V, clamp of forwarded commands
    command_timeout: float = 0.03       # s without a controller command -> 0 V, disable (MCU: 50 ms)
    state_timeout: float = 0.1          # s without a fresh valid STATE -> ERROR, commands blocked
    keepalive_period: float = 0.02      # s between disable frames while idle
    hello_retry: float = 0.1            # s between HELLO requests while waiting for one
    max_lag: float = 0.05               # s a STATE may lag the best delivery seen before it is stale
    max_joint_speed: float = 100.0      # rad/s, plausibility bound on encoder steps
    velocity_window: int = 8            # samples of the DifferenceVelocity
    on_reset: str = 'continue'          # 'continue': angles stay continuous across an MCU reset; 'raw'
    reset_warn_time: float = 5.0        # s a reset keeps the diagnostics at WARN
    silence_reopen: float = 1.0         # s without any valid frame on an open port -> reopen it
    max_in_flight: int = 3              # COMMANDs written and not yet acknowledged by a STATE; 0: no limit
    in_flight_timeout: float = 0.02     # s after the last write when a held command goes out anyway


@dataclass(frozen=True)
class Sample:
    """One STATE as published: angles (rad), velocities (rad/s), the frame, its reception time."""

    link_angle: float
    motor_angle: float
    link_velocity: float
    motor_velocity: float
    state: p.State
    received: float
    mcu_time: float     # s, MCU clock unwrapped within the boot
    #: s, host clock (that of ``received``): when the MCU took it, its time plus the smallest
    #: reception offset seen (the frame that came through fastest), never after ``received``.
    #: The read time jitters by 0.2-1.8 ms through a pty; this keeps the MCU timer's spacing.
    sampled: float


@dataclass
class LinkStats:
    """Counters shown on /diagnostics."""

    frames_in: int = 0          # valid frames of any type
    states_published: int = 0
    frames_out: int = 0
    commands_forwarded: int = 0
    commands_clamped: int = 0
    commands_nonfinite: int = 0
    commands_blocked: int = 0   # controller commands replaced by 0 V (link not healthy)
    commands_held: int = 0      # held back while max_in_flight were on their way (flow control)
    commands_superseded: int = 0   # held commands replaced by a newer one before they went out
    seq_gaps: int = 0
    frames_lost: int = 0
    resets: int = 0
    reconnects: int = 0
    disconnects: int = 0
    implausible: int = 0
    late_frames: int = 0
    unannounced: int = 0        # STATE without the HELLO of its boot
    anchor_samples: int = 0     # first STATE of an anchor (connect, reset, re-anchor): starts the velocity only
    host_watchdog_trips: int = 0
    hello_requests: int = 0
    mcu_errors: dict = field(default_factory=dict)   # ERROR report name -> latest count


#: Range of the MCU's state period the host accepts, µs (PROTOCOL.md 5, answer 6): the top end is
#: half of ``state_timeout``, so that one late frame does not block the commands.
MIN_STATE_PERIOD_US = 100
#: Longest MCU command watchdog the host accepts, ms: a slower one is no safety line.
MAX_WATCHDOG_MS = 1000


def hello_problems(h: p.Hello, cfg: LinkConfig) -> list:
    """Why the timing and clamp of a HELLO make the MCU unusable (PROTOCOL.md 5, answer 6); [] if they do not."""
    problems = []
    top = int(cfg.state_timeout * 1e6 / 2)
    if not MIN_STATE_PERIOD_US <= h.state_period_us <= top:
        problems.append(f'MCU state period {h.state_period_us} us outside [{MIN_STATE_PERIOD_US}, {top}] us '
                        f'(state_timeout = {cfg.state_timeout:g} s)')
    if not 1 <= h.watchdog_ms <= MAX_WATCHDOG_MS:
        problems.append(f'MCU command watchdog {h.watchdog_ms} ms outside [1, {MAX_WATCHDOG_MS}] ms')
    if h.u_max_mv == 0:
        problems.append('MCU output clamp 0 mV: the motor could never move')
    return problems


def _rescale(counts: int, mcu_cpr: int, host_cpr: int):
    """Counts of an MCU encoder with ``mcu_cpr`` counts/rev in the host's counts (exact when they agree)."""
    return counts if mcu_cpr == host_cpr else counts * host_cpr / mcu_cpr


class Link:
    """Host-side protocol state machine; see the module docstring."""

    def __init__(self, cfg: LinkConfig | None = None):
        self.cfg = cfg or LinkConfig()
        self.decoder = p.Decoder(accept=p.MCU_TO_HOST)
        self.stats = LinkStats()
        self.connected = False
        self.hello: Optional[p.Hello] = None       # HELLO of the current boot
        self.incompatible = ''                     # why the MCU cannot be used, '' when it can
        self.last_boot_counter: Optional[int] = None
        self.last_reset_at: Optional[float] = None
        self.last_fresh_at: Optional[float] = None  # reception time of the last published STATE
        self._last_valid_at: Optional[float] = None  # reception time of the last valid frame of any type
        self._connected_at = 0.0
        self.last_state: Optional[p.State] = None
        self.last_error: Optional[p.ErrorReport] = None
        self._cmd_seq = 0
        self._acked_seq: Optional[int] = None      # cmd_seq of the newest STATE of this boot
        self._written: deque = deque(maxlen=64)    # seq of each COMMAND written in this boot, in order
        self._held: Optional[float] = None         # a command (V) waiting for the line (flow control)
        self._last_write = -math.inf               # when the last COMMAND was written
        self._last_controller_cmd: Optional[float] = None
        self._host_timed_out = True
        self._last_keepalive = -math.inf
        self._last_hello_request = -math.inf
        self._link_base = 0                        # counts added to the raw counters ('continue')
        self._motor_base = 0
        # (link counts, motor counts, link cpr, motor cpr) of the last readable STATE of the current
        # boot counter, accepted or refused: what 'continue' carries over at the next reset
        self._carry: Optional[tuple] = None
        self.mcu_warning = ''                      # a HELLO value the host accepts but reports (WARN)
        self._rx_times: deque = deque(maxlen=800)
        self._new_boot()

    # -- connection -----------------------------------------------------------------------
    def on_connect(self, now: float) -> list:
        """The port was (re)opened: forget partial frames, ask for a HELLO, stay disabled."""
        if self.stats.disconnects > 0:
            self.stats.reconnects += 1
        self.connected = True
        self._connected_at = now
        self._last_valid_at = None
        self.decoder.reset()
        self._lose_anchor()   # the MCU may have been reset while we were away: the HELLO tells
        self._last_hello_request = -math.inf
        self.last_fresh_at = None
        return self._request_hello(now) + [self._disable_frame()]

    def on_disconnect(self, now: float) -> None:
        """The port failed or was closed."""
        if self.connected:
            self.stats.disconnects += 1
        self.connected = False
        self.decoder.reset()
        self.last_fresh_at = None

    # -- received bytes -------------------------------------------------------------------
    def on_bytes(self, data: bytes, now: float) -> tuple:
        """Feed received bytes; returns ``(samples to publish, frames to write)``."""
        samples, out = [], []
        for msg in self.decoder.feed(data):
            self.stats.frames_in += 1
            self._last_valid_at = now
            if isinstance(msg, p.State):
                s = self._on_state(msg, now, out)
                if s is not None:
                    samples.append(s)
            elif isinstance(msg, p.Hello):
                self._on_hello(msg, now)
            else:
                self.last_error = msg
                self.stats.mcu_errors[msg.name] = msg.count
        out.extend(self._release(now))
        return samples, out

    def _on_hello(self, h: p.Hello, now: float) -> None:
        cfg = self.cfg
        changed = self.last_boot_counter is not None and h.boot_counter != self.last_boot_counter
        if changed:  # an MCU reset
            self.stats.resets += 1
            self.last_reset_at = now
            if cfg.on_reset == 'continue' and self._carry is not None:
                link, motor, link_cpr, motor_cpr = self._carry
                self._link_base += _rescale(link, link_cpr, cfg.link_encoder.counts_per_rev)
                self._motor_base += _rescale(motor, motor_cpr, cfg.motor_encoder.counts_per_rev)
            elif cfg.on_reset == 'raw':
                self._link_base = self._motor_base = 0
            self._carry = None
        if changed or self.hello is None:
            self._new_boot()   # a new anchor: time base, plausibility and velocity start over
        self.hello = h
        self.last_boot_counter = h.boot_counter
        problems = []
        if h.version != p.PROTOCOL_VERSION:
            problems.append(f'MCU speaks protocol {h.version}, this bridge {p.PROTOCOL_VERSION}')
        if h.link_cpr != cfg.link_encoder.counts_per_rev:
            problems.append(f'MCU link encoder {h.link_cpr} counts/rev, '
                            f'link_encoder.counts_per_rev = {cfg.link_encoder.counts_per_rev}')
        if h.motor_cpr != cfg.motor_encoder.counts_per_rev:
            problems.append(f'MCU motor encoder {h.motor_cpr} counts/rev, '
                            f'motor_encoder.counts_per_rev = {cfg.motor_encoder.counts_per_rev}')
        problems += hello_problems(h, cfg)
        self.incompatible = '; '.join(problems)
        u_max_mv = p.volts_to_mv(min(cfg.u_max, p.WIRE_VOLTAGE_LIMIT))
        self.mcu_warning = (f'MCU clamps at {h.u_max_mv / 1000:g} V, below plant.u_max = {cfg.u_max:g} V'
                            if 0 < h.u_max_mv < u_max_mv else '')

    def _lose_anchor(self) -> None:
        """Wait for a HELLO (``_carry`` keeps the last counts for a possible re-base), start over."""
        self.hello = None
        self._last_hello_request = -math.inf   # ask at once
        self._new_boot()

    def _new_boot(self) -> None:
        self.last_state = None
        self._acked_seq = None      # the new boot's cmd_seq starts at 0: no acknowledgement to count on
        self._written = deque(maxlen=64)
        self._held = None
        self._candidate: Optional[p.State] = None
        self._new_anchor()

    def _new_anchor(self) -> None:
        """MCU time base, freshness reference and velocity start over (PROTOCOL.md 5, answers 4 and 9)."""
        self._t_base = 0.0
        self._min_offset: Optional[float] = None
        self._offset_at = 0.0
        self._vel_link = DifferenceVelocity(self.cfg.velocity_window)
        self._vel_motor = DifferenceVelocity(self.cfg.velocity_window)

    def _on_state(self, s: p.State, now: float, out: list) -> Optional[Sample]:
        h = self.hello
        if h is None or s.boot != (h.boot_counter & 0xFF):
            # a STATE of a boot we have no HELLO for: an MCU reset (or we just connected)
            self.stats.unannounced += 1
            if h is not None:
                self._lose_anchor()
            out.extend(self._request_hello(now))
            return None
        self._acked_seq = s.cmd_seq
        if self.incompatible:
            if h.version == p.PROTOCOL_VERSION and h.link_cpr > 0 and h.motor_cpr > 0:
                self._carry = (s.link_counts, s.motor_counts, h.link_cpr, h.motor_cpr)   # answer 5
            return None
        prev = self.last_state
        if prev is not None and not self._plausible(prev, s, h):
            cand = self._candidate
            if cand is None or not self._plausible(cand, s, h):
                self._candidate = s
                self.stats.implausible += 1
                return None
            # two consecutive consistent frames: re-anchor on them, the first one starts the velocity
            self._new_anchor()
            self._sample(cand, None, now)
            prev = cand
        self._candidate = None
        return self._sample(s, prev, now)

    def _sample(self, s: p.State, prev: Optional[p.State], now: float) -> Optional[Sample]:
        """Take ``s`` as the new reference; the Sample to publish, or None (first of an anchor, or stale)."""
        h = self.hello
        self._carry = (s.link_counts, s.motor_counts, h.link_cpr, h.motor_cpr)
        # MCU time, unwrapped
        if prev is not None:
            dseq = (s.seq - prev.seq) & 0xFFFF
            if dseq > 1:
                self.stats.seq_gaps += 1
                self.stats.frames_lost += dseq - 1
            self._t_base += ((s.t_us - prev.t_us) & 0xFFFFFFFF) * 1e-6
        else:
            self._t_base = s.t_us * 1e-6
        self.last_state = s
        mcu_t = self._t_base
        # lag: how much later than the best delivery seen (the minimum of rx - mcu time) this one is
        offset = now - mcu_t
        if self._min_offset is None or offset < self._min_offset:
            self._min_offset = offset
        else:  # let the minimum follow a clock drift of up to 100 ppm
            self._min_offset += 1e-4 * max(0.0, mcu_t - self._offset_at)
        self._offset_at = mcu_t
        link = self.cfg.link_encoder.angle(s.link_counts + self._link_base)
        motor = self.cfg.motor_encoder.angle(s.motor_counts + self._motor_base)
        v_link = self._vel_link.update(link, mcu_t)
        v_motor = self._vel_motor.update(motor, mcu_t)
        if prev is None:
            # the first sample of an anchor has no velocity yet: published, it would read 0 rad/s
            # whatever the joints do (answer 9)
            self.stats.anchor_samples += 1
            return None
        if offset - self._min_offset > self.cfg.max_lag:
            self.stats.late_frames += 1
            return None
        self.last_fresh_at = now
        self.stats.states_published += 1
        self._rx_times.append(now)
        return Sample(link, motor, v_link, v_motor, s, now, mcu_t, min(mcu_t + self._min_offset, now))

    def _plausible(self, a: p.State, b: p.State, h: p.Hello) -> bool:
        """Tell whether ``b`` can follow ``a`` in one boot.

        Sequence ahead by 1..4096, MCU time consistent with it, encoder steps within
        ``max_joint_speed``.
        """
        dseq = (b.seq - a.seq) & 0xFFFF
        if not 1 <= dseq <= 4096:
            return False
        period = h.state_period_us * 1e-6
        dt = ((b.t_us - a.t_us) & 0xFFFFFFFF) * 1e-6
        if dt > dseq * period + 0.25:
            return False
        span = self.cfg.max_joint_speed * (dt + period)
        for enc, da in ((self.cfg.link_encoder, b.link_counts - a.link_counts),
                        (self.cfg.motor_encoder, b.motor_counts - a.motor_counts)):
            if abs(da) > span / enc.resolution + 2:
                return False
        return True

    # -- commands -------------------------------------------------------------------------
    def should_reopen(self, now: float) -> bool:
        """No valid frame of any kind for ``silence_reopen`` s on an open port: close and reopen it."""
        last = self._last_valid_at if self._last_valid_at is not None else self._connected_at
        return self.connected and now - last > self.cfg.silence_reopen

    def healthy(self, now: float) -> bool:
        """Fresh, valid, announced STATE frames arrive: commands may reach the motor."""
        return (self.connected and self.hello is not None and not self.incompatible
                and self.last_fresh_at is not None and now - self.last_fresh_at <= self.cfg.state_timeout)

    def command(self, volts, now: float) -> bytes:
        """A controller command (V): the frame to write. 0 V, disabled, unless it is finite and the link healthy."""
        self._last_controller_cmd = now
        self._host_timed_out = False
        try:
            v = float(volts)
        except (TypeError, ValueError):
            v = math.nan
        if not math.isfinite(v):
            self.stats.commands_nonfinite += 1
            self._held = None           # a held command never outlives a refusal
            return self._disable_frame()
        if not self.healthy(now):
            self.stats.commands_blocked += 1
            self._held = None
            return self._disable_frame()
        if abs(v) > self.cfg.u_max:
            self.stats.commands_clamped += 1
        if self._backed_up(now):
            if self._held is not None:
                self.stats.commands_superseded += 1
            self.stats.commands_held += 1
            self._held = v
            return b''
        if self._held is not None:      # the line took it meanwhile: the newer one goes instead
            self.stats.commands_superseded += 1
            self._held = None
        return self._forward(v, now)

    def _forward(self, v: float, now: float) -> bytes:
        self.stats.commands_forwarded += 1
        self._last_write = now
        return self._frame(p.Command.from_volts(self._next_seq(), v, True, self.cfg.u_max))

    def in_flight(self) -> Optional[int]:
        """Count the COMMANDs written since the one the newest STATE acknowledges (None: not known).

        Not known (no flow control then) before a STATE of this boot, or when its ``cmd_seq`` is
        none of the last 64 this boot wrote: 0 before the boot's first COMMAND, or an MCU that
        does not fill it in.
        """
        written, acked = self._written, self._acked_seq
        if acked is None or acked not in written:
            return None
        return len(written) - 1 - written.index(acked)

    def _backed_up(self, now: float) -> bool:
        """Whether a command now would queue behind ``max_in_flight`` others (PROTOCOL.md, "Flow control")."""
        n, cfg = self.in_flight(), self.cfg
        return (cfg.max_in_flight > 0 and n is not None and n >= cfg.max_in_flight
                and now - self._last_write < cfg.in_flight_timeout)

    def _release(self, now: float) -> list:
        """The held command's frame, once the line takes it (and the link is still healthy)."""
        if self._held is None or self._backed_up(now):
            return []
        v, self._held = self._held, None
        if self._host_timed_out or not self.healthy(now):
            return []     # the host watchdog or the link took over meanwhile: no old command
        return [self._forward(v, now)]

    def poll(self, now: float) -> list:
        """Call every few ms: host watchdog, keepalive while idle, HELLO requests. Returns frames to write."""
        out = []
        if not self.connected:
            return out
        if self._last_controller_cmd is None or now - self._last_controller_cmd > self.cfg.command_timeout:
            if not self._host_timed_out:
                self._host_timed_out = True
                self.stats.host_watchdog_trips += 1
                self._last_keepalive = -math.inf
            if now - self._last_keepalive >= self.cfg.keepalive_period:
                self._last_keepalive = now
                out.append(self._disable_frame())
        out.extend(self._release(now))     # (in_flight_timeout: no STATE acknowledged it)
        if self.hello is None:
            out.extend(self._request_hello(now))
        return out

    def shutdown_frames(self) -> bytes:
        """Disable, three times (one may be corrupted on the way)."""
        return b''.join(self._disable_frame() for _ in range(3))

    @property
    def host_timed_out(self) -> bool:
        return self._host_timed_out

    @property
    def commanded(self) -> bool:
        """A controller has sent at least one command."""
        return self._last_controller_cmd is not None

    def _next_seq(self) -> int:
        self._cmd_seq = (self._cmd_seq + 1) & 0xFFFF
        self._written.append(self._cmd_seq)
        return self._cmd_seq

    def _frame(self, msg) -> bytes:
        self.stats.frames_out += 1
        return p.encode(msg)

    def _disable_frame(self) -> bytes:
        return self._frame(p.Command(flags=0, seq=self._next_seq(), u_mv=0))

    def _request_hello(self, now: float) -> list:
        if now - self._last_hello_request < self.cfg.hello_retry:
            return []
        self._last_hello_request = now
        self.stats.hello_requests += 1
        return [self._frame(p.HelloRequest())]

    # -- diagnostics ----------------------------------------------------------------------
    def state_rate(self, now: float, window: float = 1.0) -> float:
        """Published STATE frames per second over the last ``window`` s."""
        n = sum(1 for t in self._rx_times if now - t <= window)
        return n / window

    def report(self, now: float) -> tuple:
        """``(level, message, values)`` for /diagnostics; level 0 OK, 1 WARN, 2 ERROR.

        Call once per diagnostics period: corrupt frames, sequence gaps, late and
        implausible frames since the previous call make it WARN.
        """
        st, d = self.stats, self.decoder.stats
        counters = {'crc_errors': d.crc_errors, 'framing_errors': d.framing_errors,
                    'length_errors': d.length_errors, 'unknown_type': d.unknown_type,
                    'seq_gaps': st.seq_gaps, 'late_frames': st.late_frames,
                    'implausible': st.implausible}
        prev = getattr(self, '_report_prev', {})
        self._report_prev = dict(counters)
        recent = {k: v - prev.get(k, 0) for k, v in counters.items() if v - prev.get(k, 0) > 0}
        level, message = self._level(now)
        if level == 0 and recent:
            level = 1
            message = 'since the last report: ' + ', '.join(f'{v} {k.replace("_", " ")}'
                                                            for k, v in recent.items())
        s, h = self.last_state, self.hello
        in_flight = self.in_flight()
        values = {
            'connected': self.connected,
            'healthy': self.healthy(now),
            'frames_in': st.frames_in, 'frames_out': st.frames_out,
            'states_published': st.states_published,
            'state_rate_hz': round(self.state_rate(now), 1),
            'crc_errors': d.crc_errors, 'framing_errors': d.framing_errors,
            'length_errors': d.length_errors, 'unknown_type': d.unknown_type,
            'seq_gaps': st.seq_gaps, 'frames_lost': st.frames_lost,
            'resets': st.resets, 'reconnects': st.reconnects, 'disconnects': st.disconnects,
            'implausible': st.implausible, 'late_frames': st.late_frames,
            'unannounced_states': st.unannounced, 'hello_requests': st.hello_requests,
            'commands_forwarded': st.commands_forwarded, 'commands_clamped': st.commands_clamped,
            'commands_nonfinite': st.commands_nonfinite, 'commands_blocked': st.commands_blocked,
            'commands_held': st.commands_held, 'commands_superseded': st.commands_superseded,
            'commands_in_flight': in_flight if in_flight is not None else -1,
            'host_watchdog_trips': st.host_watchdog_trips,
            'last_frame_age_ms': (round((now - self.last_fresh_at) * 1e3, 1)
                                  if self.last_fresh_at is not None else -1.0),
            'mcu_boot_counter': h.boot_counter if h else -1,
            'mcu_protocol_version': h.version if h else -1,
            'mcu_firmware': f'{h.fw_version >> 8}.{h.fw_version & 0xFF}' if h else '',
            'mcu_state_period_us': h.state_period_us if h else -1,
            'mcu_watchdog_ms': h.watchdog_ms if h else -1,
            'mcu_u_max_mv': h.u_max_mv if h else -1,
            'mcu_enabled': bool(s and s.enabled), 'mcu_watchdog': bool(s and s.watchdog),
            'mcu_driver_fault': bool(s and s.driver_fault),
            'applied_voltage': s.voltage if s else 0.0,
        }
        for name, count in sorted(st.mcu_errors.items()):
            values[f'mcu_err_{name}'] = count
        return level, message, values

    def _level(self, now: float) -> tuple:
        if not self.connected:
            return 2, 'serial port not open'
        if self.incompatible:
            return 2, 'MCU not usable: ' + self.incompatible
        if self.hello is None:
            return 2, 'no HELLO from the MCU'
        if self.last_fresh_at is None or now - self.last_fresh_at > self.cfg.state_timeout:
            age = 'never' if self.last_fresh_at is None else f'{(now - self.last_fresh_at) * 1e3:.0f} ms ago'
            return 2, f'no valid state frame (last {age}): output disabled'
        s = self.last_state
        if s is not None and s.driver_fault:
            return 2, 'motor driver fault'
        if self.mcu_warning:
            return 1, self.mcu_warning
        if self.last_reset_at is not None and now - self.last_reset_at <= self.cfg.reset_warn_time:
            extra = ('angles carried over' if self.cfg.on_reset == 'continue'
                     else 'encoders re-zeroed at the reset position')
            return 1, f'MCU reset detected (boot counter {self.hello.boot_counter}): {extra}'
        if s is not None and s.watchdog and self.commanded and not self._host_timed_out:
            return 1, 'MCU watchdog tripped'
        if self.commanded and self._host_timed_out:
            return 1, f'no motor command for {self.cfg.command_timeout * 1e3:.0f} ms: output disabled'
        return 0, 'running' if self.commanded else 'idle: no motor command, output disabled'
