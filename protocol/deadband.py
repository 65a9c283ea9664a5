"""Perceptual deadband coding of a vector signal (IEEE 1918.1.1 spirit), and its reconstruction.

The *active* side (the operator's 1 kHz position stream) sends a sample only
when it differs perceptibly from the last one it sent (Hinterseer et al.,
IEEE TSP 2008; Weber's law: the just-noticeable difference grows with the
magnitude of the stimulus)::

    send x  iff  |x - x_sent| > max(k * |x_sent|, floor)

with ``|.|`` the Euclidean norm, ``k`` the Weber fraction (default 0.10, the
project's design value; task degradation was measured only above 0.27,
Chaudhari et al. 2011) and ``floor`` an absolute threshold in the signal's
units so that a signal near 0 (a position near the workspace centre) is not
sent at every tick for tremor-sized changes. The default floor, 0.5 mm, is
below the hand's position JND (a few millimetres) and above the sim hand's
tremor (0.02 mm). The first sample is always sent.

The *passive* side (the remote robot) holds the last value received
(zero-order hold) - :class:`HoldReconstructor`.

Guarantee (the codec's invariant, tested): after every :meth:`DeadbandEncoder.offer`,
the receiver's held value ``x_sent`` satisfies
``|x - x_sent| <= max(k * |x_sent|, floor)`` for the current sample ``x``
(equality allowed); i.e. the reconstruction error is bounded by the threshold.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from protocol.errors import UsageError

#: Defaults: Weber fraction and absolute floor (metres, for positions).
DEFAULT_FRACTION = 0.10
DEFAULT_FLOOR = 5e-4


def check_deadband(fraction: float, floor: float = DEFAULT_FLOOR) -> None:
    """:class:`UsageError` naming the field unless ``0 <= fraction <= 1`` and ``floor >= 0``."""
    if not (isinstance(fraction, int | float) and math.isfinite(fraction) and 0 <= fraction <= 1):
        raise UsageError(f"deadband: the Weber fraction must be in [0, 1], got {fraction!r}")
    if not (isinstance(floor, int | float) and math.isfinite(floor) and floor >= 0):
        raise UsageError(f"deadband floor: must be a finite number >= 0, got {floor!r}")


class DeadbandEncoder:
    """Decides, sample by sample, which samples of a vector signal to send.

    Parameters
    ----------
    fraction : Weber fraction ``k`` (0 disables the relative part; with ``floor``
        0 too, every changed sample is sent)
    floor : absolute threshold, signal units (default 0.5 mm for positions in m)
    """

    def __init__(self, fraction: float = DEFAULT_FRACTION, floor: float = DEFAULT_FLOOR) -> None:
        check_deadband(fraction, floor)
        self.fraction = float(fraction)
        self.floor = float(floor)
        self.last_sent: np.ndarray | None = None
        self.offered = 0
        self.sent = 0

    def threshold(self) -> float:
        """The change (signal units) the next sample must exceed to be sent."""
        if self.last_sent is None:
            return 0.0
        return max(self.fraction * float(np.linalg.norm(self.last_sent)), self.floor)

    def offer(self, sample: Sequence[float] | np.ndarray) -> bool:
        """Whether ``sample`` (n,) must be sent; if so it becomes the receiver's value."""
        x = np.asarray(sample, dtype=np.float64)
        self.offered += 1
        if self.last_sent is not None:
            change = float(np.linalg.norm(x - self.last_sent))
            if change <= self.threshold():
                return False
        self.last_sent = x.copy()
        self.sent += 1
        return True

    @property
    def reduction(self) -> float:
        """Fraction of offered samples not sent (0 before any)."""
        return 1.0 - self.sent / self.offered if self.offered else 0.0


class HoldReconstructor:
    """The passive side: the last value received (zero-order hold), ``None`` before any."""

    def __init__(self) -> None:
        self.value: np.ndarray | None = None
        self.received = 0

    def receive(self, sample: Sequence[float] | np.ndarray) -> np.ndarray:
        self.value = np.asarray(sample, dtype=np.float64).copy()
        self.received += 1
        return self.value


def deadband_mask(
    samples: np.ndarray, fraction: float = DEFAULT_FRACTION, floor: float = DEFAULT_FLOOR
) -> np.ndarray:
    """``(m,) bool``: which rows of ``samples (m, n)`` a :class:`DeadbandEncoder` sends."""
    enc = DeadbandEncoder(fraction, floor)
    return np.array([enc.offer(s) for s in np.asarray(samples, dtype=np.float64)], dtype=bool)


__all__ = [
    "DEFAULT_FLOOR",
    "DEFAULT_FRACTION",
    "DeadbandEncoder",
    "HoldReconstructor",
    "check_deadband",
    "deadband_mask",
]
