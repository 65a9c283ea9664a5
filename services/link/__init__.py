"""The link emulator: an application-level delay line between operator and remote site.

:mod:`services.link.models` (one direction: :class:`DirectionConfig`,
:class:`DelayLine`) and :mod:`services.link.profiles` (:class:`LinkProfile`,
:data:`PROFILES`, :func:`load_profile`, :func:`profile_for_rtt`) are pure and
clock-free; :mod:`services.link.relay` runs them on real ZeroMQ sockets.
"""

from services.link.models import DelayLine, DirectionConfig
from services.link.profiles import PROFILES, LinkProfile, load_profile, profile_for_rtt

__all__ = [
    "PROFILES",
    "DelayLine",
    "DirectionConfig",
    "LinkProfile",
    "load_profile",
    "profile_for_rtt",
]
