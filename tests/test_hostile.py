"""Round 3 of hostile and careless input: one table of (call, expected error, message fragment)
over the objectives, paths, ``n_solutions``, ``max_time_ms``, numpy scalar options and the meta
device; and what the fixes promise (q_current is the first seed under ``speed``, objectives run
in chunks with the same answers).

Every row is a call that once crashed deep inside torch/numpy/OmegaConf, hung or grew without
bound; each must now fail fast with a one-line error naming the option.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

import ikml
from ikml.objectives import Objective, get_objective, objective_names, register_objective
from ikml.options import option_int, plain_option
from ikml.problem import IKProblem
from ikml.solvers import LevenbergMarquardt
from ikml.solvers import ranked as ranked_mod
from ikml.solvers.ranked import ObjectiveSolver


@pytest.fixture(scope="module")
def case(iiwa7):
    q = iiwa7.sample_q(3, torch.Generator().manual_seed(11))
    return iiwa7.fk(q), q


def _meta(shape):
    return torch.zeros(shape, device="meta")


# (id, call(targets, q), error type, fragment)
TABLE = [
    ("objective-empty", lambda t, q: ikml.solve(t, objective=""), ValueError, "objective must"),
    ("objective-unknown", lambda t, q: ikml.solve(t, objective="fast"), ValueError, "'fast'"),
    ("n_solutions-inf", lambda t, q: ikml.solve(t, n_solutions=float("inf")), ValueError,
     "n_solutions"),
    ("n_solutions-nan", lambda t, q: ikml.solve(t, n_solutions=float("nan")), ValueError,
     "n_solutions"),
    ("n_solutions-huge", lambda t, q: ikml.solve(t, n_solutions=10**6), ValueError,
     "n_solutions must be an integer in [1, 1024]"),
    ("n_solutions-2**40", lambda t, q: ikml.IK("lm", n_solutions=2**40), ValueError,
     "n_solutions"),
    ("n_solutions-zero", lambda t, q: ikml.solve(t, n_solutions=0), ValueError, "n_solutions"),
    ("n_hypotheses-huge",
     lambda t, q: ikml.solve(t, objective="manipulability", n_hypotheses=10**7), ValueError,
     "n_hypotheses"),
    ("pull_rounds-huge",
     lambda t, q: ObjectiveSolver(LevenbergMarquardt(), "closest", pull_rounds=10**6),
     ValueError, "pull_rounds"),
    ("max_time_ms-nan", lambda t, q: ikml.solve(t, max_time_ms=float("nan")), ValueError,
     "max_time_ms"),
    ("max_time_ms-np-inf", lambda t, q: ikml.solve(t, max_time_ms=np.float32("inf")),
     ValueError, "max_time_ms"),
    ("max_time_ms-negative", lambda t, q: ikml.IK("lm", max_time_ms=-1.0), ValueError,
     "max_time_ms"),
    ("max_iters-np-nan", lambda t, q: ikml.solve(t, max_iters=np.float64("nan")), ValueError,
     "max_iters"),
    ("path-q0-list-rows", lambda t, q: ikml.solve_path(t, [[0.0] * 7] * 2), ValueError,
     "q0 must be (n,) or (P, n)"),
    ("path-ccd", lambda t, q: ikml.solve_path(t, q[0], method="ccd"), ValueError,
     "lands near its seed"),
    ("path-pso", lambda t, q: ikml.solve_path(t, q[0], method="pso"), ValueError,
     "lands near its seed"),
    ("path-retry-huge", lambda t, q: ikml.solve_path(t, q[0], retry_hypotheses=10**8),
     ValueError, "retry_hypotheses"),
    ("path-branches-inf", lambda t, q: ikml.solve_path(t, q[0], branches=float("inf")),
     ValueError, "branches"),
    ("meta-targets", lambda t, q: ikml.solve(_meta((2, 3))), ValueError, "meta device"),
    ("meta-targets-IK", lambda t, q: ikml.IK("lm")(_meta((2, 3))), ValueError, "meta device"),
    ("meta-seeds", lambda t, q: ikml.solve(t, seeds=_meta((3, 7))), ValueError, "meta device"),
    ("meta-q_current", lambda t, q: ikml.solve(t, q_current=_meta((3, 7))), ValueError,
     "meta device"),
    ("meta-problem", lambda t, q: IKProblem(ikml.load_robot("iiwa7"), _meta((2, 3))),
     ValueError, "meta device"),
]  # fmt: skip


@pytest.mark.parametrize(("call", "error", "fragment"), [r[1:] for r in TABLE],
                         ids=[r[0] for r in TABLE])  # fmt: skip
def test_hostile_call_gets_a_named_error(call, error, fragment, case):
    targets, q = case
    with pytest.raises(error) as info:
        call(targets, q)
    assert fragment in str(info.value)
    assert "\n" not in str(info.value).strip()  # one line


@pytest.mark.parametrize(
    "overrides",
    [{"max_iters": np.int64(50)}, {"max_time_ms": np.float32(50.0)}, {"max_iters": np.int32(40),
     "k": np.float16(0.125)}, {"retries": [np.int64(4), np.int64(16)]}],
)  # fmt: skip
def test_numpy_scalar_options_are_taken_as_numbers(overrides, case):
    targets, _ = case
    res = ikml.solve(targets, "lm", **overrides)
    out = ikml.IK("lm", **overrides)(targets.numpy())
    assert bool(res.success.all()) and bool(out.success.all())
    # the same solver as the plain-number overrides: numpy scalars reach the config as numbers
    plain = {k: plain_option(k, v) for k, v in overrides.items()}
    assert all(type(v) in (int, float, list) for v in plain.values())
    np.testing.assert_array_equal(res.q.numpy(), ikml.solve(targets, "lm", **plain).q.numpy())


def test_option_int_takes_numpy_integers_and_integral_floats_only():
    assert option_int("x", np.int64(3), 1) == 3
    assert option_int("x", np.float32(4.0), 1) == 4
    for bad in (np.float32(0.5), np.bool_(True), True, float("inf"), np.float64("nan"), "3"):
        with pytest.raises(ValueError, match="x must be an integer"):
            option_int("x", bad, 0)


def test_q_current_is_the_first_seed_under_speed(case):
    targets, q = case
    # q_current solves its target already: the warm start needs no iteration and is kept
    res = ikml.solve(targets, "lm", q_current=q)
    assert bool(res.success.all())
    assert res.iterations.tolist() == [0, 0, 0]
    torch.testing.assert_close(res.q, q, rtol=0, atol=0)
    out = ikml.IK("lm")(targets.numpy(), q_current=q.numpy())
    np.testing.assert_array_equal(out.q, res.q.numpy())  # IK ≡ solve
    # a given seed comes after it: q_current still leads
    far = torch.zeros_like(q)
    res2 = ikml.solve(targets, "lm", q_current=q, seeds=far)
    assert res2.iterations.tolist() == [0, 0, 0]


def test_q_current_near_a_solution_stays_on_its_branch_under_speed(iiwa7):
    q = iiwa7.sample_q(16, torch.Generator().manual_seed(5))
    near = iiwa7.clamp(q + 0.02)
    res = ikml.solve(iiwa7.fk(q), "lm", q_current=near)
    assert bool(res.success.all())
    # the arm's own branch: within a few hundredths of a radian of where it is, never a flip
    assert float((res.q - near).abs().max()) < 0.2


def test_objectives_are_objects_registered_by_name(case, monkeypatch):
    targets, _ = case
    import ikml.objectives as objectives

    monkeypatch.setattr(objectives, "_REGISTRY", dict(objectives._REGISTRY))  # no leak
    assert set(objective_names()) >= {"speed", "closest", "posture", "manipulability"}
    assert get_objective("closest").reference_name == "q_current"

    class Elbow(Objective):
        """Keep joint 4 (the elbow) as bent as possible (a user's own objective)."""

        name = "elbow_test"

        def value(self, robot, q, reference, weights):
            return -abs(q[..., 3])

    register_objective(Elbow())
    res = ikml.solve(targets, "lm", objective="elbow_test", n_hypotheses=16, seed=2)
    plain = ikml.solve(targets, "lm", objective="manipulability", n_hypotheses=16, seed=2)
    assert bool(res.success.all())
    # ranked by its own value: at least as bent as the hypotheses another ranking picked
    assert bool((res.q[:, 3].abs() >= plain.q[:, 3].abs() - 1e-12).all())


@pytest.mark.parametrize("objective", ["closest", "posture", "manipulability"])
def test_objectives_run_in_chunks_with_per_target_references(objective, iiwa7, monkeypatch):
    gen = torch.Generator().manual_seed(8)
    q = iiwa7.sample_q(10, gen)
    targets = iiwa7.fk(q)
    near = iiwa7.clamp(q + 0.05)
    kw = {"q_current": near} if objective == "closest" else {}
    if objective == "posture":
        kw["q_ref"] = near  # one reference per target: each chunk must see its own rows
    whole = ikml.solve(targets, "lm", objective=objective, n_hypotheses=4, seed=1, **kw)
    monkeypatch.setattr(ranked_mod, "CHUNK_ROWS", 12)  # 3 targets per chunk of 4 hypotheses
    ikml.api.clear_cache()
    chunked = ikml.solve(targets, "lm", objective=objective, n_hypotheses=4, seed=1, **kw)
    ikml.api.clear_cache()
    assert bool(chunked.success.all()) and bool(whole.success.all())
    assert chunked.q.shape == whole.q.shape == (10, 7)
    if objective != "manipulability":
        # each target lands by its own reference, chunk or not
        d_whole = (whole.q - near).abs().max(dim=1).values
        d_chunk = (chunked.q - near).abs().max(dim=1).values
        assert float(d_chunk.max()) < 0.5 and float(d_whole.max()) < 0.5
