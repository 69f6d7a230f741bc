"""What a long CAN delay costs a design, said before it starts (no numerics imported: the design
methods call it, and ``ocm validate`` without loading them)."""

from __future__ import annotations

import threading
import warnings
from contextlib import contextmanager

__all__ = ["LongDelayWarning", "LONG_DELAY_TICKS", "warn_long_delay", "long_delay_said"]

_said = threading.local()  # per thread: a caller has said it for the designs it runs


class LongDelayWarning(UserWarning):
    """The CAN delay is long in ticks: the design's closed loops carry the delay line as states,
    so its time grows about with the cube of the delay."""


#: above this CAN delay (ticks) a design warns of its time (:class:`LongDelayWarning`)
LONG_DELAY_TICKS = 40


def warn_long_delay(delay_samples: int, ts: float, stacklevel: int = 3) -> None:
    """A :class:`LongDelayWarning` before a design for a delay of more than
    :data:`LONG_DELAY_TICKS` ticks (measured on the 2-core AMD EPYC of the README, 7 Hz plant,
    with the dead-zone check's ring reduction: 4.0 s at 20 ticks, 10.9 s at 40, 100.8 s at 80;
    the eigenvalue problems of the dead-zone check and the frequency responses are cubic in the
    closed loop's order, which grows with the delay line). A user who gave the delay in ms
    where ticks were asked sees it at once."""
    if delay_samples > LONG_DELAY_TICKS and not getattr(_said, "on", False):
        est = 10.9 * (delay_samples / 40.0) ** 3.2  # through the measurements at 40 and 80 ticks
        when = f"{est / 60.0:.0f} min" if est < 5400.0 else f"{est / 3600.0:.1f} h"
        warnings.warn(f"a CAN delay of {delay_samples} ticks ({delay_samples * ts * 1e3:g} ms at {ts:g} s a tick, "
                      f"[sensors] w2_delay_samples): the design's closed loops carry the delay line, and its time "
                      f"grows about with the cube of the delay (11 s at 40 ticks, 101 s at 80 on the README's 2-core "
                      f"machine): about {when} a design there", LongDelayWarning, stacklevel=stacklevel)  # fmt: skip


@contextmanager
def long_delay_said():
    """Inside (on this thread), :func:`warn_long_delay` is silent: for a caller that said it once
    for the several designs it runs (``design_best``)."""
    before = getattr(_said, "on", False)
    _said.on = True
    try:
        yield
    finally:
        _said.on = before
