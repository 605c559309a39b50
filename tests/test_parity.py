"""`ikml.IK` and `ikml.solve` check what a caller gives the same way, with the same errors, and
neither reports success that a float64 check would deny (hardening round 2, item 6)."""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch

import ikml


@pytest.fixture(scope="module")
def ik():
    return ikml.IK("lm")


def _target() -> np.ndarray:
    return np.array([[0.3, 0.1, 0.4]])


def _same_error(ik, targets, match: str, **solve_kw) -> None:
    with pytest.raises((ValueError, TypeError)) as via_ik:
        ik(targets, **{k: v for k, v in solve_kw.items() if k == "seed"})
    with pytest.raises((ValueError, TypeError)) as via_solve:
        ikml.solve(targets, method="lm", **solve_kw)
    assert type(via_ik.value) is type(via_solve.value)
    assert str(via_ik.value) == str(via_solve.value)
    assert re.search(match, str(via_ik.value)), str(via_ik.value)


@pytest.mark.parametrize(
    ("targets", "match"),
    [
        (np.array([[True, False, True]]), "real numbers.*bool"),
        (np.zeros((1, 3), dtype=np.longdouble) + 0.3, "real numbers.*float128|longdouble"),
        (np.array([[1 + 2j, 0, 0]]), "real numbers.*complex"),
        (np.array([["a", "b", "c"]]), "real numbers"),
        (np.array([[0.1, np.nan, 0.3]]), "non-finite"),
        (np.zeros((1, 4)), "targets must be"),
    ],
)
def test_bad_targets_get_the_same_error_from_ik_and_solve(ik, targets, match):
    if targets.dtype == np.longdouble and np.finfo(np.longdouble).bits == 64:
        pytest.skip("longdouble is float64 on this platform")
    _same_error(ik, targets, match)


@pytest.mark.parametrize("seed", [1.5, True, "5", 2**70, -1])
def test_bad_seeds_get_the_same_error_from_ik_and_solve(ik, seed):
    _same_error(ik, _target(), r"seed must be an integer in \[0, 2\*\*63\)", seed=seed)


def test_matrices_and_other_byte_orders_are_solved_alike(ik):
    t = _target()
    want = ik(t, seed=3)
    for other in (np.matrix(t), t.astype(">f8"), t.astype(np.float32).astype(np.float64)):
        got = ik(other, seed=3)
        np.testing.assert_array_equal(got.q, ik(np.asarray(other, dtype=np.float64), seed=3).q)
        res = ikml.solve(other, method="lm", seed=3)
        assert res.q.shape == (1, 7)
    np.testing.assert_array_equal(ik(np.matrix(t), seed=3).q, want.q)
    np.testing.assert_array_equal(ik(t.astype(">f8"), seed=3).q, want.q)


def test_tolerances_and_devices_are_checked_by_name():
    with pytest.raises(ValueError, match="tol_mm must be a positive number, got '1'"):
        ikml.solve(_target(), tol_mm="1")
    with pytest.raises(ValueError, match="tol_mm must be a positive number, got '1'"):
        ikml.IK("lm", tol_mm="1")
    with pytest.raises(ValueError, match="rot_tol_deg must be a positive number"):
        ikml.solve(_target(), rot_tol_deg=float("nan"))
    with pytest.raises(ValueError, match="device must be auto, cpu or cuda"):
        ikml.solve(_target(), device="gpu0")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="torch sees no CUDA device"):
            ikml.solve(_target(), device="cuda")


def test_half_precision_targets_report_errors_in_float64():
    robot = ikml.load_robot("iiwa7")
    t = robot.fk(robot.sample_q(16, torch.Generator().manual_seed(0))).to(torch.bfloat16)
    res = ikml.solve(t, method="lm", tol_mm=5.0)
    assert res.err_mm.dtype == torch.float64
    # the reported error is that of q against the bf16 targets, to float64 precision
    ref = torch.linalg.norm(robot.fk(res.q) - t.double(), dim=1) * 1000.0
    torch.testing.assert_close(res.err_mm, ref, rtol=0, atol=1e-9)


def test_float32_results_marked_solved_are_inside_the_float64_limits():
    robot = ikml.load_robot("iiwa7")
    q = robot.sample_q(300, torch.Generator().manual_seed(1))
    q[:, 2] = robot.limits[2, 1]  # solutions at a limit: float32 rounds it outward
    t = robot.fk(q)
    for backend in ("kernel", "torch"):
        res = ikml.solve(t, method="lm", dtype="float32", backend=backend)
        inside = robot.within_limits(res.q.double(), tol_rad=0.0)
        assert bool(inside[res.success].all()), backend
        assert res.success_rate > 0.9, backend
    lim32 = robot.limits_in(torch.float32).double()
    assert (lim32[:, 0] >= robot.limits[:, 0]).all() and (lim32[:, 1] <= robot.limits[:, 1]).all()
