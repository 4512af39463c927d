"""Array namespaces: one implementation of each equation for the live tick and for batches of trials.

The plant (:mod:`fjm_sim.plant`), the law (:mod:`fjm_controller.synergetic`), the PID baseline and
the Kalman observer write their equations once, on state components (``x1, x2, x3, x4`` rather
than a state vector), against a namespace ``xp`` of the few functions that differ between a
Python float and a NumPy array: :data:`SCALAR` for the live tick (plain ``math``, no array
overhead) and :data:`NUMPY` for :mod:`fjm_controller.batch`, where every component is an
array over trials. ``+ - * / **`` and ``abs`` need no namespace: they already work on both.

Both namespaces give the same IEEE results function by function (``math.sin`` and ``numpy.sin``
may differ in the last bit on some platforms; tests/test_batch.py bounds the effect over a run).
"""

from __future__ import annotations

import math
from types import SimpleNamespace


def _where(cond, a, b):
    return a if cond else b


def _clip(x, lo, hi):
    # NaN passes through, as with numpy.minimum(numpy.maximum(...))
    return lo if x < lo else hi if x > hi else x


#: Python floats (the live tick).
SCALAR = SimpleNamespace(name='scalar', sin=math.sin, cos=math.cos, tanh=math.tanh, copysign=math.copysign,
                         floor=math.floor, isfinite=math.isfinite, where=_where, clip=_clip,
                         minimum=min, maximum=max)


def _numpy_namespace() -> SimpleNamespace:
    import numpy as np

    def clip(x, lo, hi):
        # numpy.clip pays a dispatch that costs more than the two ufuncs on short arrays
        return np.minimum(np.maximum(x, lo), hi)

    return SimpleNamespace(name='numpy', sin=np.sin, cos=np.cos, tanh=np.tanh, copysign=np.copysign,
                           floor=np.floor, isfinite=np.isfinite, where=np.where, clip=clip,
                           minimum=np.minimum, maximum=np.maximum)


def __getattr__(name: str):
    # NUMPY is built on first use, so a scalar-only user (the live tick) never imports numpy for it
    if name == 'NUMPY':
        ns = _numpy_namespace()
        globals()['NUMPY'] = ns
        return ns
    raise AttributeError(name)
