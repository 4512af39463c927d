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
