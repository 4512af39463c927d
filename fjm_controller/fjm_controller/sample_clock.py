"""The period each control step integrates over: the samples' own spacing, by their stamps.

A wall-clock timer on an ordinary computer ticks with 0.1-1 ms of jitter, while the encoders are
sampled on a steady clock (the sim's schedule, the MCU's timer). A step that integrates the
observer and the law (eq. (7), (21)) over the time between two *ticks* predicts motion over, say,
3.2 ms and then corrects with angles taken 2.5 ms after the previous ones: at 5 rad/s the
innovation is 3.5 mrad, two counts, and u kicks. Offline (case 1, d = 50 N*m, encoders), a tick
jitter of 0.3 ms (half-normal) took the total variation of u over the first 0.6 s from 24.2 V to
51-58 V with the tick's time, 0.6 ms to 94-105 V; with the samples' spacing (and the reference
on their clock, below) it stayed at 24.5-24.9 V (``tests/test_sample_clock.py``). The stamps must
then be sample times: the sim's are, the bridge maps the MCU's clock onto the host's
(``fjm_bridge.link.Sample.sampled``).

So a step with a fresh sample integrates over ``stamp - t``, where ``t`` is the stamp time the
observer is at; a step without one (the estimator predicts over a missing sample) over the wall
time, and ``t`` moves on by it. Whether the stamps can be trusted is judged on the samples' own
spacing, the stamp less that of the last sample used: not where it is under half a period or over
``max_dt`` (the first step, a publisher's clock that jumped, or stamps that are not sample times),
or where it parts by more than ``max_skew`` from the wall time since that sample; then the wall
time is used, counted, and ``t`` is put on the stamp.

After the controller was frozen for 5 s, the first sample it took was one from
5 s ago, 2.5 ms after the last it had used (DDS delivers what queued up in order); stepped over
2.5 ms, the loop drove on that old state and ran the link into its limit, where over the wall
time it is a stall (``bad_dt``) and the fault policy restarts the loop. A gap shorter than the
actuator's timeout is the stamps' to span (the motor ran on the last command all through it, as the
observer assumes): when the publisher stopped with the controller (one process held up, the sim
beside the controller in ``fjm-composed``), the sample a tick finds after 13.6 ms really is 2.5 ms
after the last, and stepped over the 13.6 ms the observer ran 58 mrad ahead of the link and u
kicked by 13 V (this bound was 4 periods then). The controller node sets ``max_skew`` to the
actuator's timeout less two periods (45 ms at 400 Hz); longer gaps take the wall time as before,
where the loop's stall path knows the motor went to 0 V.

``t`` never goes back on a trusted sample. When samples arrive late in a bunch (a serial port or
DDS holding a few up for 3-6 ms), a tick without one predicts over the wall time, and the late
sample then arrives with a stamp at or before ``t``: it is a short correction step of
:attr:`SampleClock.MIN_STEP` periods, and the next sample takes the rest. This clock used to judge
that spacing against ``t`` itself: under half a period, it took the wall time and put ``t`` back
on the stamp, so each such sample added up to a period the samples never spent, and the observer
and the law ran ahead of the reference. Through QEMU beside a busy process one run had 24 of them
in the move, its steps summed to 1.066 s over 1.055 s of wall time, and it overshot 8 counts (P.O.
0.8 %, the sim's floor is 0.5 %); replayed offline with its step timing it did again, and did not
with the reference on the steps' time. Offline, with 5-10 % of the samples held up 3-6 ms, P.O.
was 0.37-5.0 % before and 0.33-0.38 % since (0.37 % with none held up; ``tests/test_sample_clock.py``).

The reference must move on the same clock: sampled at the tick's own time, a tick 0.9 ms late
reads the reference 0.9 ms further on while the state is 2.5 ms newer, and mid-move (6 rad/s)
the error jumps by 5 mrad (one-tick kicks of 3-4 V, seen through QEMU). So the reference is read
at :attr:`SampleClock.ref_time`: the previous one plus this step's period, pulled towards the
wall clock by ``slew`` of the difference per step (it follows the drift of the sample clock, a
tick's jitter moves it by 0.5 %), and put back on the wall clock if they part by over ``max_lag``.
"""

from __future__ import annotations

import math

#: Where a step's period comes from: ``stamps`` (the samples' spacing) or ``clock`` (the tick's).
SOURCES = ('stamps', 'clock')


class SampleClock:
    """Period of each control step, s, from the samples' header stamps (see the module docstring).

    Parameters
    ----------
    period : nominal control period, s
    source : ``stamps`` or ``clock`` (the wall time between ticks, as before)
    max_dt : longest spacing taken from the stamps, s (the loop refuses longer periods anyway)
    slew : share of the difference to the wall clock that :attr:`ref_time` takes up per step
    max_lag : s; :attr:`ref_time` further than this from the wall clock is put back on it
    max_skew : s; a spacing further than this from the wall time is not taken (see above)

    Attributes
    ----------
    ref_time : s (the clock of ``now``), when this step reads the reference
    ref_dt : s, how far :attr:`ref_time` moved in this step
    """

    #: shortest step a trusted sample takes, in periods (the observer had predicted past its stamp)
    MIN_STEP = 0.1

    def __init__(self, period: float, source: str = 'stamps', max_dt: float = 0.25,
                 slew: float = 0.005, max_lag: float = 0.02, max_skew: float = 0.045):
        if source not in SOURCES:
            raise ValueError(f'dt_source = {source!r} is not one of {", ".join(SOURCES)}')
        self.period = period
        self.source = source
        self.max_dt = max_dt
        self.slew = slew
        self.max_lag = max_lag
        self.max_skew = max_skew
        self.fallbacks = 0          # steps with a fresh sample that took the wall time instead
        self.ref_time = math.nan
        self.ref_dt = 0.0
        self._t = None              # s, the stamp time the observer is at
        self._last = None           # s, stamp of the last sample a step used
        self._wall = 0.0            # s, wall time of the predicted steps since that one
        self._ref_anchored = False

    def anchor(self, stamp: float) -> None:
        """The observer restarts at the sample stamped ``stamp`` (s; NaN: not known, the next step anchors)."""
        self._t = self._last = stamp if math.isfinite(stamp) else None
        self._wall = 0.0
        self._ref_anchored = False

    def step(self, wall_dt: float, stamp: float, fresh: bool, now: float = math.nan) -> float:
        """The period of this step, s; sets :attr:`ref_time` and :attr:`ref_dt`.

        Parameters
        ----------
        wall_dt : wall time since the previous step, s
        stamp : header stamp of the newest sample, s (any clock, consecutive stamps are subtracted)
        fresh : whether this step uses a sample the previous one did not
        now : this tick's time, s (the clock the reference is timed on)
        """
        dt = wall_dt
        if fresh:
            if self.source == 'stamps' and self._last is not None:
                advance = stamp - self._last        # the samples' own spacing, by their stamps
                if (0.5 * self.period <= advance <= self.max_dt
                        and abs(advance - (self._wall + wall_dt)) <= self.max_skew):
                    # the observer may have predicted past this stamp: a short step, never back
                    dt = max(stamp - self._t, self.MIN_STEP * self.period)
                    self._t += dt
                else:
                    self.fallbacks += 1
                    self._t = stamp
            else:
                self._t = stamp
            if not math.isfinite(stamp):
                self._t = None
            self._last = stamp if self._t is not None else None
            self._wall = 0.0
        elif self._t is not None:
            self._t += wall_dt      # the estimator predicts over the missing sample
            self._wall += wall_dt
        prev = self.ref_time
        if self.source == 'clock' or not self._ref_anchored or not abs(now - (prev + dt)) <= self.max_lag:
            ref = now               # (also the first step after an anchor, and a NaN)
        else:
            ref = prev + dt
            ref += self.slew * (now - ref)
        self.ref_dt = ref - prev if self._ref_anchored and math.isfinite(ref - prev) else wall_dt
        self.ref_time = ref
        self._ref_anchored = math.isfinite(ref)
        return dt
