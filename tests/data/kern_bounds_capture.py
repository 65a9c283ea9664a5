"""Rebuild ``tests/data/kern_bounds.npz``: real calls of ``certify.triangle_bounds`` and
the bounds main's kernel (commit 7b8755a) returned, and likewise of ``certify.fan_bounds``
(the bounds and the reparametrisations), for ``tests/test_kern_bitwise.py``.

Run with main's code (``python tests/data/kern_bounds_capture.py OUT.npz``): it wraps
``triangle_bounds`` while tessellating every study and free-form shape at eps 0.01 and
0.002, one- and two-sided, and keeps from each of the 32 rows three calls (first,
middle, last) and from each call up to 16 triangles of one patch: infinite ones, ones
whose entry is an estimate, ones that were split, then others (a fixed seed). A triangle's
bound depends on its own inputs only (the kernel's lanes are independent), so a subset
of a call is a call. Only the patch the kept triangles lie in is stored (each entry's rounding
allowance is its own patch's, so the bounds do not change).
"""

import sys

import numpy as np

from tessellator import STUDY_SHAPES, adaptive, certify, tessellate, two_sided
from tessellator.freeform import FREEFORM_SHAPES

SHAPES = {**STUDY_SHAPES, **FREEFORM_SHAPES}
PER_CALL = 16


def main(path: str) -> None:
    rows: dict[tuple, list] = {}
    original = certify.triangle_bounds

    def wrapped(patches, patch_u, patch_v, params, corners, **kw):
        out = original(patches, patch_u, patch_v, params, corners, **kw)
        rows[current].append(
            (patches, *(np.array(x) for x in (patch_u, patch_v, params, corners)), kw, out.copy())
        )
        return out

    fans: dict[tuple, list] = {}
    original_fan = certify.fan_bounds

    def wrapped_fan(patches, patch_u, patch_v, cells, pole, rim, pole_low, **kw):
        out, reparams = original_fan(
            patches, patch_u, patch_v, cells, pole, rim, pole_low, **kw, return_reparam=True
        )
        args = (patch_u, patch_v, cells, pole, rim, pole_low)
        fans[current].append((patches, *(np.array(x) for x in args), kw, out, reparams))
        return out

    adaptive.triangle_bounds = two_sided.triangle_bounds = wrapped
    adaptive.fan_bounds = wrapped_fan
    for name in SHAPES:
        for eps in (0.01, 0.002):
            for sided in (False, True):
                current = (name, eps, sided)
                rows[current] = []
                fans[current] = []
                tessellate(SHAPES[name](), eps, two_sided=sided)
    adaptive.triangle_bounds = two_sided.triangle_bounds = original
    adaptive.fan_bounds = original_fan
    rng = np.random.default_rng(15)
    names = ("nets", "shapes", "u_int", "v_int", "params", "corners", "options", "out")
    names += ("sizes", "rows", "fan_nets", "fan_shapes", "fan_u_int", "fan_v_int", "fan_cells")
    names += ("fan_pole", "fan_rim", "fan_low", "fan_options", "fan_out", "fan_reparams")
    names += ("fan_sizes", "fan_rows")
    fields: dict[str, list] = {name: [] for name in names}
    for key, calls in rows.items():
        for index in sorted({0, len(calls) // 2, len(calls) - 1}):
            patches, pu, pv, prm, cor, kw, out = calls[index]
            if len(out) == 0:
                continue
            split = kw.get("split_above", np.inf)
            estimate = kw.get("estimate_above", 0.0)
            whole = original(patches, pu, pv, prm, cor, reparam=kw.get("reparam", True),
                             bubble=kw.get("bubble", False), threads=1)  # fmt: skip
            strata = [
                np.nonzero(np.isinf(whole))[0],
                np.nonzero(
                    np.isfinite(whole) & (whole > split * max(estimate, 1.0)) & (estimate > 0)
                )[0],
                np.nonzero(np.isfinite(whole) & (whole > split))[0],
                np.arange(len(whole)),
            ]
            # one patch per call (the first stratum's, at random): the nets stay small
            anchor = rng.choice(next(x for x in strata if len(x)))
            same = np.nonzero((pu == pu[anchor]) & (pv == pv[anchor]))[0]
            pick: list[int] = []
            for rank, stratum in enumerate(strata):
                left = rng.permutation(np.setdiff1d(np.intersect1d(stratum, same), pick))
                room = PER_CALL - len(pick) if rank == len(strata) - 1 else 4
                pick.extend(left[: max(0, min(room, PER_CALL - len(pick)))].tolist())
            pick = np.array(sorted(pick), np.int64)
            # only the patch the picked triangles lie in (re-indexed)
            iu, iv = pu[pick[0]], pv[pick[0]]
            fields["nets"].append(patches.nets[iu : iu + 1, iv : iv + 1].ravel())
            fields["shapes"].append(patches.nets[iu : iu + 1, iv : iv + 1].shape)
            fields["u_int"].append(patches.u_intervals[iu])
            fields["v_int"].append(patches.v_intervals[iv])
            fields["params"].append(prm[pick])
            fields["corners"].append(cor[pick])
            fields["options"].append(
                [kw.get("reparam", True), kw.get("bubble", False), split, estimate]
            )
            fields["out"].append(out[pick])
            fields["sizes"].append(len(pick))
            fields["rows"].append(f"{key[0]} {key[1]} {int(key[2])}")
    # pole fans: the first and the last call of each row, the cells of one patch
    for key, calls in fans.items():
        for index in sorted({0, len(calls) - 1} if calls else set()):
            patches, pu, pv, cells, pole, rim, low, kw, out, reparams = calls[index]
            pick = np.nonzero((pu == pu[0]) & (pv == pv[0]))[0]
            iu, iv = pu[0], pv[0]
            fields["fan_nets"].append(patches.nets[iu : iu + 1, iv : iv + 1].ravel())
            fields["fan_shapes"].append(patches.nets[iu : iu + 1, iv : iv + 1].shape)
            fields["fan_u_int"].append(patches.u_intervals[iu])
            fields["fan_v_int"].append(patches.v_intervals[iv])
            for name, x in (("cells", cells), ("pole", pole), ("rim", rim), ("low", low)):
                fields[f"fan_{name}"].append(x[pick])
            fields["fan_options"].append([kw.get("reparam", True), kw.get("split_above", np.inf)])
            fields["fan_out"].append(out[pick])
            fields["fan_reparams"].append(reparams[pick])
            fields["fan_sizes"].append(len(pick))
            fields["fan_rows"].append(f"{key[0]} {key[1]} {int(key[2])}")
    flat = ("nets", "params", "corners", "out", "fan_nets", "fan_cells", "fan_pole", "fan_rim")
    flat += ("fan_low", "fan_out", "fan_reparams")
    arrays = {k: np.concatenate(v) if k in flat else np.array(v) for k, v in fields.items()}
    np.savez_compressed(path, **arrays)
    k = len(arrays["sizes"])
    arrays["out"] = [0] * arrays["sizes"].sum()
    fan_calls, cells = len(arrays["fan_sizes"]), arrays["fan_sizes"].sum()
    print(k, "calls", len(arrays["out"]), "triangles;", fan_calls, "fan calls", cells, "cells")


if __name__ == "__main__":
    main(sys.argv[1])
