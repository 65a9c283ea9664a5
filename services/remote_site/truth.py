"""The truth of a simulated site as a :class:`protocol.remote.SiteTruth` message.

Opt-in (``mmt serve remote-site --publish-truth``): viewers and recordings show
the published model against where the objects really are, and plot the model
error as the corrections converge. The operator's MMT loop never subscribes to it.
"""

from __future__ import annotations

import math

from protocol.remote import SiteTruth, TruthObject
from services.remote_site.frames import matrix_to_quat
from services.remote_site.site import RemoteSite


def _finite_or_none(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def truth_objects(site: RemoteSite) -> list[TruthObject]:
    """Every object of ``site``: true pose (site frame, m), scale, stiffness, model error."""
    out = []
    for name in site.object_names():
        pose = site.truth_pose(name)
        error = site.model_error(name)
        q = matrix_to_quat(pose.rotation)
        out.append(
            TruthObject(
                id=name,
                position=tuple(float(x) for x in pose.translation),
                orientation=tuple(float(x) for x in q),
                scale_m=float(pose.scale),
                stiffness=float(site.objects[site.env.index(name)].truth.material.stiffness),
                discovered=site.published_pose(name) is not None,
                surface_mm=_finite_or_none(error["surface_mm"]),
                pose_mm=_finite_or_none(error["pose_mm"]),
                stiffness_error=_finite_or_none(error["stiffness"]),
            )
        )
    return out


def truth_message(site: RemoteSite, sender: str, seq: int, sent: float) -> SiteTruth:
    """The ``site_truth`` message of ``site`` now."""
    return SiteTruth(
        sender=sender,
        seq=seq,
        sent=sent,
        time_s=site.time_s,
        model_seq=site.model_seq,
        objects=truth_objects(site),
    )


__all__ = ["truth_message", "truth_objects"]
