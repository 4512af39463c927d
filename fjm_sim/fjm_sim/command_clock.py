"""When a motor command acts on the simulated plant (no rclpy).

On the rig the MCU takes a command in the moment it arrives: it is never descheduled. The sim is
a process beside others, and one that did not run for a while takes in the commands queued
meanwhile late; applied from their receipt they reach the motor that much late, an actuator delay
the rig does not have (measured: a sim stopped for 15 ms of every 30 ran the loop away). So a
command acts from when it was *sent*, by the DDS source timestamp of the publisher.
"""

from __future__ import annotations

from typing import Optional

#: How the sim times a command: from its send time (source timestamp) or its receipt.
COMMAND_TIMES = ('sent', 'received')

#: s: a send time further back than this is not believed (another host's clock, a stall the sim
#: skips anyway: it catches up at most 0.25 s, fjm_sim.sim_node.MAX_CATCHUP)
MAX_BACKDATE = 0.25


def effective_time(received_mono_ns: int, now_wall_ns: int, source_wall_ns: Optional[int],
                   previous_ns: int = 0, max_backdate: float = MAX_BACKDATE) -> int:
    """The monotonic time (ns) from which a command acts.

    Parameters
    ----------
    received_mono_ns : receipt, ``time.monotonic_ns()``
    now_wall_ns : ``time.time_ns()`` read with it: maps the wall clock onto the monotonic one
    source_wall_ns : the publisher's source timestamp (ns, system clock), or None / 0 without one
    previous_ns : when the previous command acts: commands keep their order
    max_backdate : s; a send time earlier than this before the receipt, or after it (another
        host's clock ahead of this one), is not believed, and the receipt counts

    Returns
    -------
    The send time on the monotonic clock, within ``[received - max_backdate, received]`` and not
    before ``previous_ns``; else the receipt.
    """
    t = received_mono_ns
    if source_wall_ns:
        sent = source_wall_ns - (now_wall_ns - received_mono_ns)
        if received_mono_ns - int(max_backdate * 1e9) <= sent <= received_mono_ns:
            t = sent
    return max(t, min(previous_ns, received_mono_ns))


class CommandTimeline:
    """The voltage on the motor over time, from timed commands: the actuator of the sim.

    A command acts from its time until the next one, or for ``timeout_ns`` after it, then 0 V
    (the MCU's command timeout, ``ControlLoop.ACTUATOR_TIMEOUT``). Times are monotonic ns.

    Parameters
    ----------
    timeout_ns : how long a command acts without a newer one, ns
    """

    def __init__(self, timeout_ns: int):
        self.timeout_ns = timeout_ns
        self.pending: list[tuple[int, float]] = []   # (t_ns, u V) not acting yet, in order
        self.u = 0.0                # V, the command acting now
        self.t_cmd: Optional[int] = None   # when it started to act; None: none acts (0 V)
        self.last_ns = 0            # when the newest command acts: a later one never acts before
        self.timeouts = 0           # commands that ran out without a newer one
        self.timed_out = True       # no command acts now

    def add(self, u: float, received_ns: int, now_wall_ns: Optional[int] = None,
            source_wall_ns: Optional[int] = None) -> int:
        """Queue a command (V, already clamped) received at ``received_ns``; returns when it acts.

        With ``now_wall_ns`` it acts from its send time (:func:`effective_time`), else from its receipt.
        """
        t = received_ns
        if now_wall_ns is not None:
            t = effective_time(received_ns, now_wall_ns, source_wall_ns, self.last_ns)
        self.last_ns = t
        self.pending.append((t, u))
        return t

    def segments(self, t0: int, t1: int) -> list[tuple[float, int]]:
        """The piecewise-constant voltage over ``[t0, t1]``: ``[(u V, duration ns), ...]`` in order.

        Takes in the queued commands due by ``t1``; a command queued for before ``t0`` acts from
        ``t0`` (time already integrated is not rewritten).
        """
        out: list[tuple[float, int]] = []
        pending = self.pending
        while pending and pending[0][0] <= t1:
            t_c, u = pending.pop(0)
            if t_c > t0:
                self._hold(t0, t_c, out)
                t0 = t_c
            self.u, self.t_cmd = u, t_c
            self.timed_out = False
        self._hold(t0, t1, out)
        return out

    def _hold(self, t0: int, t1: int, out: list) -> None:
        """The acting command from t0 to t1, 0 V after its timeout."""
        if self.t_cmd is not None:
            t_off = self.t_cmd + self.timeout_ns
            if t_off >= t1:
                out.append((self.u, t1 - t0))
                return
            if t_off > t0:
                out.append((self.u, t_off - t0))
                t0 = t_off
            self.u, self.t_cmd = 0.0, None
            self.timeouts += 1
            self.timed_out = True
        if t1 > t0:
            out.append((0.0, t1 - t0))
