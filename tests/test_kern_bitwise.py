"""The certified triangle bounds are bitwise those of main's kernel (commit 7b8755a).

``tests/data/kern_bounds.npz`` holds 1214 triangles of 85 real ``triangle_bounds``
calls (every study and free-form shape at eps 0.01 and 0.002, one- and two-sided;
including entries that were split and entries that are estimates) and the bounds
main's kernel returned for them (``tests/data/kern_bounds_capture.py`` rebuilds it). A
kernel that is only faster must return exactly these numbers; a change of the bounds
themselves needs its own theorem and tests (module docstring of
:mod:`tessellator.certify`)."""

from pathlib import Path

import numpy as np

from tessellator import certify
from tessellator.knots import BezierPatches

DATA = Path(__file__).parent / "data" / "kern_bounds.npz"


def _calls():
    data = np.load(DATA)
    nets_at = np.concatenate([[0], np.cumsum([np.prod(s) for s in data["shapes"]])])
    tri_at = np.concatenate([[0], np.cumsum(data["sizes"])])
    for k, shape in enumerate(data["shapes"]):
        nets = data["nets"][nets_at[k] : nets_at[k + 1]].reshape(shape)
        patches = BezierPatches(nets, data["u_int"][k][None], data["v_int"][k][None])
        rows = slice(tri_at[k], tri_at[k + 1])
        zeros = np.zeros(data["sizes"][k], np.int64)
        reparam, bubble, split, estimate = data["options"][k]
        options = {"reparam": bool(reparam), "bubble": bool(bubble), "split_above": split}
        options["estimate_above"] = estimate
        yield str(data["rows"][k]), (patches, zeros, zeros, data["params"][rows],
                                     data["corners"][rows]), options, data["out"][rows]  # fmt: skip


def test_captured_calls_cover_the_paths():
    """The set exercises the split and the estimate, and both psi degrees."""
    calls = list(_calls())
    assert len({row for row, *_ in calls}) == 32
    split = [(out > o["split_above"]).sum() for _, _, o, out in calls]
    estimated = [(out > o["split_above"] * o["estimate_above"]).sum() for _, _, o, out in calls]
    assert sum(split) > 100 and sum(estimated) > 10
    assert {o["bubble"] for _, _, o, _ in calls} == {False, True}


def test_bounds_bitwise_as_main():
    for row, args, options, expected in _calls():
        got = certify.triangle_bounds(*args, **options, threads=1)
        np.testing.assert_array_equal(got, expected, err_msg=row)
        # a triangle's bound is its own: one at a time gives the same numbers
        for t in range(0, len(expected), 5):
            one = [x[t : t + 1] for x in args[1:]]
            alone = certify.triangle_bounds(args[0], *one, **options, threads=1)
            assert alone[0] == expected[t], row


def _fan_calls():
    data = np.load(DATA)
    nets_at = np.concatenate([[0], np.cumsum([np.prod(s) for s in data["fan_shapes"]])])
    cell_at = np.concatenate([[0], np.cumsum(data["fan_sizes"])])
    for k, shape in enumerate(data["fan_shapes"]):
        nets = data["fan_nets"][nets_at[k] : nets_at[k + 1]].reshape(shape)
        patches = BezierPatches(nets, data["fan_u_int"][k][None], data["fan_v_int"][k][None])
        rows = slice(cell_at[k], cell_at[k + 1])
        zeros = np.zeros(data["fan_sizes"][k], np.int64)
        cells = [data[f"fan_{name}"][rows] for name in ("cells", "pole", "rim", "low")]
        reparam, split = data["fan_options"][k]
        options = {"reparam": bool(reparam), "split_above": split}
        expected = data["fan_out"][rows], data["fan_reparams"][rows]
        yield str(data["fan_rows"][k]), (patches, zeros, zeros, *cells), options, expected


def test_fan_bounds_bitwise_as_main():
    """Pole fans (sphere, bullet, hourglass, patches32; bilinear one-sided, reparametrised
    and split two-sided): bounds and reparametrisations as main's."""
    calls = list(_fan_calls())
    assert len(calls) >= 20 and {o["reparam"] for _, _, o, _ in calls} == {False, True}
    for row, args, options, (bounds, reparams) in calls:
        got, got_reparams = certify.fan_bounds(*args, **options, return_reparam=True)
        np.testing.assert_array_equal(got, bounds, err_msg=row)
        np.testing.assert_array_equal(got_reparams, reparams, err_msg=row)
        # strided and read-only inputs: the same numbers
        frozen = [np.asfortranarray(x) for x in args[1:]]
        for x in frozen:
            x.flags.writeable = False
        np.testing.assert_array_equal(certify.fan_bounds(args[0], *frozen, **options), bounds)
