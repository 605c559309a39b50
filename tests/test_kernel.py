"""The compiled Newton kernel, held to the torch path (the oracle) on every arm and target kind."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import ikml
from ikml import kernels
from ikml.problem import IKProblem
from ikml.robot import Robot, from_urdf, load_robot
from ikml.solvers import LevenbergMarquardt, NewtonRaphson

URDF = Path(__file__).parent / "data" / "arm7.urdf"
SOLVERS = {"lm": LevenbergMarquardt, "nr": NewtonRaphson}


@pytest.fixture(scope="module", params=["iiwa7", "iiwa7_std", "urdf"])
def arm(request) -> Robot:
    if request.param == "urdf":
        return from_urdf(URDF, end_link="tool")
    return load_robot(request.param)


def _targets(robot: Robot, n: int, kind: str, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    q_true = robot.sample_q(n, torch.Generator().manual_seed(seed))
    pose = robot.fk_pose(q_true)
    if kind == "position":
        return q_true, pose[:, :3, 3]
    if kind == "pose":
        return q_true, pose
    return q_true, torch.cat([pose[:, :3, 3], pose[:, :3, 2]], dim=1)  # flange z direction


def _pair(method: str, **kw):
    cls = SOLVERS[method]
    return cls(backend="kernel", **kw), cls(backend="torch", **kw)


@pytest.mark.parametrize("kind", ["position", "pose", "axis"])
@pytest.mark.parametrize("method", ["lm", "nr"])
def test_kernel_matches_torch_from_the_same_seeds(arm, method, kind):
    """Same seeds, no restarts: the iteration is deterministic, so the same q, errors and
    iteration counts (up to rounding, amplified by chaotic NR on some rows)."""
    _, targets = _targets(arm, 120, kind, seed=1)
    seeds = arm.sample_q(120 * 2, torch.Generator().manual_seed(2)).reshape(120, 2, arm.dof)
    # undamped NR is chaotic near singular configurations: rounding differences grow with every
    # step, so it is compared over fewer steps
    kern, ref = _pair(method, retries=[], max_iters=15 if method == "lm" else 5)
    problem = IKProblem(arm, targets, history=True)
    a, b = kern.solve(problem, seeds), ref.solve(problem, seeds)
    close = (a.q - b.q).abs().amax(dim=1) < 1e-8
    assert close.float().mean() >= 0.95
    assert bool((a.success == b.success)[close].all())
    assert bool((a.iterations == b.iterations)[close].all())
    # q within 1e-8 rad moves a flange ~1 m out by up to ~1e-8 m: 1e-5 mm
    torch.testing.assert_close(a.err_mm[close], b.err_mm[close], atol=1e-5, rtol=0)
    assert abs(a.success_rate - b.success_rate) <= 0.03
    # the histories end at the reported error, and agree where every seed's path does (LM;
    # undamped NR is chaotic near singularities, so its other seed may drift apart)
    torch.testing.assert_close(a.history_mm[-1], a.err_mm)
    if method == "lm":
        t = min(a.history_mm.shape[0], b.history_mm.shape[0])
        torch.testing.assert_close(
            a.history_mm[:t, close], b.history_mm[:t, close], atol=1e-7, rtol=0
        )
    if kind != "position":
        # q within 1e-8 rad turns the flange by up to ~1e-8 rad: 1e-6 deg is 2e-8 rad
        torch.testing.assert_close(a.rot_err_deg[close], b.rot_err_deg[close], atol=1e-6, rtol=0)


@pytest.mark.parametrize("kind", ["position", "pose", "axis"])
def test_kernel_reports_the_true_errors_of_its_q(arm, kind):
    _, targets = _targets(arm, 80, kind, seed=3)
    res = LevenbergMarquardt(backend="kernel").solve(
        IKProblem(arm, targets), generator=torch.Generator().manual_seed(0)
    )
    err_m, rot = IKProblem(arm, targets).errors(res.q)
    torch.testing.assert_close(res.err_mm, err_m * 1000, atol=1e-9, rtol=0)
    if kind != "position":
        torch.testing.assert_close(res.rot_err_deg, torch.rad2deg(rot), atol=1e-6, rtol=0)
    assert bool(arm.within_limits(res.q, tol_rad=0.0).all())
    assert res.success_rate >= 0.97
    assert bool((res.err_mm[res.success] < 1.0).all())


@pytest.mark.parametrize("method", ["lm", "nr"])
def test_restarts_reach_the_same_success_on_both_backends(iiwa7, method):
    """With restarts the two draw different random seeds: compare what they achieve."""
    _, targets = _targets(iiwa7, 400, "position", seed=4)
    kern, ref = _pair(method, retries=[4, 16])
    problem = IKProblem(iiwa7, targets)
    a = kern.solve(problem, generator=torch.Generator().manual_seed(0))
    b = ref.solve(problem, generator=torch.Generator().manual_seed(0))
    assert a.success_rate >= 0.995 and b.success_rate >= 0.995
    single = kern.__class__(backend="kernel", retries=[]).solve(
        problem, generator=torch.Generator().manual_seed(0)
    )
    assert single.success_rate < a.success_rate  # the restarts did something
    # a restarted target has used every step of its failed round
    restarted = ~single.success
    assert bool((a.iterations[restarted] >= kern.max_iters).all())


@pytest.mark.parametrize("kind", ["position", "pose"])
def test_given_seeds_run_a_round_at_a_time_on_both_backends(iiwa7, kind):
    """seeds_per_round=1: seed 0, then seed 1 only where seed 0 failed, each for
    seed_round_iters steps (no contraction rule); the exact solution as the last seed is
    reached last, not first."""
    q_true, targets = _targets(iiwa7, 48, kind, seed=12)
    far = iiwa7.sample_q(48 * 2, torch.Generator().manual_seed(13)).reshape(48, 2, 7)
    seeds = torch.cat([far, q_true[:, None]], dim=1)  # (48, 3, 7): two far, then the answer
    problem = IKProblem(iiwa7, targets, history=True)
    got = {}
    for backend in ("kernel", "torch"):
        grouped = LevenbergMarquardt(backend=backend, retries=[], seeds_per_round=1,
                                     seed_round_iters=2, seed_round_contraction=0)  # fmt: skip
        got[backend] = grouped.solve(problem, seeds)
        lockstep = LevenbergMarquardt(backend=backend, retries=[], max_iters=2)
        together = lockstep.solve(problem, seeds)
        assert bool((together.iterations == 0).all())  # the answer is among the first round's
        res = got[backend]
        assert res.success_rate == 1.0
        # the same as solving from each seed alone, in order, until one converges
        one = [lockstep.solve(problem, seeds[:, i : i + 1]) for i in range(3)]
        first, second = one[0].success, ~one[0].success & one[1].success
        third = ~one[0].success & ~one[1].success
        assert int(third.sum()) >= 10  # most far seeds need more than two steps
        for rows, alone, before in ((first, one[0], 0), (second, one[1], 2), (third, one[2], 4)):
            torch.testing.assert_close(res.q[rows], alone.q[rows], atol=0, rtol=0)
            assert bool((res.iterations[rows] == alone.iterations[rows] + before).all())
        torch.testing.assert_close(res.q[third], q_true[third], atol=0, rtol=0)
        torch.testing.assert_close(res.history_mm[-1], res.err_mm)  # rounds fill the history
    a, b = got["kernel"], got["torch"]
    assert bool((a.iterations == b.iterations).all())
    torch.testing.assert_close(a.q, b.q, atol=1e-8, rtol=0)
    with pytest.raises(ValueError, match="seeds_per_round"):
        LevenbergMarquardt(seeds_per_round=0)
    with pytest.raises(ValueError, match="seed_round_iters"):
        LevenbergMarquardt(seed_round_iters=-1)


@pytest.mark.parametrize("kind", ["position", "pose"])
def test_a_contracting_seed_round_goes_on_past_its_soft_cap(iiwa7, kind):
    """seed_round_contraction: past seed_round_iters steps a round goes on while each step
    shrinks its best score below ρ times the last. A seed near the answer (Newton's basin)
    then finishes its own round, where with ρ = 0 it hands over to the next seed after one
    step; both backends take the same steps."""
    q_true, targets = _targets(iiwa7, 48, kind, seed=14)
    near = q_true + 0.15 * (torch.rand(48, 7, generator=torch.Generator().manual_seed(15)) - 0.5)
    near = iiwa7.clamp(near)
    seeds = torch.stack([near, q_true], dim=1)  # (48, 2, 7): close, then the answer itself
    problem = IKProblem(iiwa7, targets.clone(), tol_mm=1e-6, rot_tol_deg=1e-7)
    got = {}
    for backend in ("kernel", "torch"):
        opts = dict(backend=backend, retries=[], seeds_per_round=1, seed_round_iters=1)
        off = LevenbergMarquardt(seed_round_contraction=0, **opts).solve(problem, seeds)
        on = LevenbergMarquardt(**opts).solve(problem, seeds)
        alone = LevenbergMarquardt(backend=backend, retries=[]).solve(problem, seeds[:, :1])
        assert off.success_rate == 1.0 and on.success_rate == 1.0
        # without the rule one step from the close seed rarely meets 1e-6 mm: the answer wins
        handed = (off.q - q_true).abs().amax(dim=1) == 0
        assert handed.float().mean() >= 0.8
        # with it the close seed converges in its own round, as it does alone
        own = alone.success & (on.q - q_true).abs().amax(dim=1).gt(0)
        assert own.float().mean() >= 0.8
        torch.testing.assert_close(on.q[own], alone.q[own], atol=0, rtol=0)
        assert bool((on.iterations[own] == alone.iterations[own]).all())
        assert bool((on.iterations[own] > 1).any())  # past the soft cap of one step
        got[backend] = on
    a, b = got["kernel"], got["torch"]
    assert bool((a.iterations == b.iterations).all())
    torch.testing.assert_close(a.q, b.q, atol=1e-8, rtol=0)
    with pytest.raises(ValueError, match="seed_round_contraction"):
        LevenbergMarquardt(seed_round_contraction=1.5)


def test_refine_joints_and_their_restarts_keep_the_other_joints(iiwa7):
    q_true, targets = _targets(iiwa7, 64, "position", seed=5)
    seeds = q_true.clone()
    seeds[:, :4] = iiwa7.sample_q(64, torch.Generator().manual_seed(6))[:, :4]
    for backend in ("kernel", "torch"):
        solver = NewtonRaphson(refine_joints=[0, 1, 2, 3], retries=[4], backend=backend)
        res = solver.solve(IKProblem(iiwa7, targets), seeds, generator=torch.Generator())
        torch.testing.assert_close(res.q[:, 4:], seeds[:, 4:], rtol=0, atol=0)
        assert res.success_rate > 0.8


@pytest.mark.parametrize("kind", ["position", "pose"])
def test_float32_kernel_matches_float32_torch(iiwa7, kind):
    _, targets = _targets(iiwa7, 100, kind, seed=7)
    seeds = iiwa7.sample_q(100, torch.Generator().manual_seed(8))
    kern, ref = _pair("lm", retries=[], dtype="float32")
    a, b = kern.solve(IKProblem(iiwa7, targets), seeds), ref.solve(IKProblem(iiwa7, targets), seeds)
    assert a.q.dtype == torch.float32 and b.q.dtype == torch.float32
    assert abs(a.success_rate - b.success_rate) <= 0.03
    both = a.success & b.success
    assert both.float().mean() > 0.6
    # errors are scored in float64 for both
    err_m, _ = IKProblem(iiwa7, targets).errors(a.q)
    torch.testing.assert_close(a.err_mm.double(), err_m * 1000, atol=1e-9, rtol=0)


def test_kernel_is_deterministic_across_thread_counts(iiwa7):
    _, targets = _targets(iiwa7, 3000, "position", seed=9)
    problem = IKProblem(iiwa7, targets)
    runs = [
        LevenbergMarquardt(backend="kernel", threads=n).solve(
            problem, generator=torch.Generator().manual_seed(11)
        )
        for n in (1, 2, 3)
    ]
    for other in runs[1:]:
        torch.testing.assert_close(other.q, runs[0].q, rtol=0, atol=0)
        assert torch.equal(other.iterations, runs[0].iterations)
    again = LevenbergMarquardt(backend="kernel").solve(
        problem, generator=torch.Generator().manual_seed(11)
    )
    torch.testing.assert_close(again.q, runs[0].q, rtol=0, atol=0)
    other_seed = LevenbergMarquardt(backend="kernel").solve(
        problem, generator=torch.Generator().manual_seed(12)
    )
    assert not torch.equal(other_seed.q, runs[0].q)


def test_kernel_results_do_not_depend_on_the_batch(iiwa7):
    """Each target draws from its own stream: alone or in a batch, the same answer when the
    stream index is the same (the first target of a batch is target 0 alone)."""
    _, targets = _targets(iiwa7, 50, "position", seed=10)
    solver = LevenbergMarquardt(backend="kernel")
    batch = solver.solve(IKProblem(iiwa7, targets), generator=torch.Generator().manual_seed(3))
    alone = solver.solve(IKProblem(iiwa7, targets[:1]), generator=torch.Generator().manual_seed(3))
    torch.testing.assert_close(alone.q[0], batch.q[0], rtol=0, atol=0)


def test_tolerance_down_to_a_micrometre(iiwa7):
    _, targets = _targets(iiwa7, 300, "position", seed=12)
    for tol_mm in (1.0, 1e-3):
        res = LevenbergMarquardt(backend="kernel").solve(
            IKProblem(iiwa7, targets, tol_mm=tol_mm), generator=torch.Generator().manual_seed(0)
        )
        assert res.success_rate >= 0.99
        assert bool((res.err_mm[res.success] < tol_mm).all())


def test_auto_backend_picks_the_kernel_on_cpu_only_without_autograd(iiwa7):
    problem = IKProblem(iiwa7, _targets(iiwa7, 2, "position", seed=13)[1])
    assert LevenbergMarquardt().backend_for(problem) == (
        "kernel" if kernels.available() else "torch"
    )
    assert LevenbergMarquardt(differentiable=True).backend_for(problem) == "torch"
    assert LevenbergMarquardt(backend="torch").backend_for(problem) == "torch"
    with pytest.raises(ValueError, match="backend 'kernel'"):
        LevenbergMarquardt(backend="kernel", differentiable=True).backend_for(problem)
    with pytest.raises(ValueError, match="backend must be one of"):
        LevenbergMarquardt(backend="fast")
    with pytest.raises(ValueError, match="threads"):
        LevenbergMarquardt(threads=0)


def test_bad_inputs_are_clear_errors_on_the_kernel_path(iiwa7):
    _, targets = _targets(iiwa7, 3, "position", seed=14)
    solver = LevenbergMarquardt(backend="kernel")
    outside = torch.zeros(3, 7, dtype=torch.float64)
    outside[2, 1] = 3.0
    with pytest.raises(ValueError, match=r"seeds\[2, 0\].*outside the joint limits"):
        solver.solve(IKProblem(iiwa7, targets), outside)
    with pytest.raises(ValueError, match="seeds must be"):
        solver.solve(IKProblem(iiwa7, targets), torch.zeros(3, 6, dtype=torch.float64))
    with pytest.raises(ValueError, match="zero tool-axis direction"):
        IKProblem(iiwa7, torch.zeros(2, 6, dtype=torch.float64))


def test_axis_targets_leave_the_rotation_about_the_axis_free(iiwa7):
    q_true, targets = _targets(iiwa7, 100, "axis", seed=15)
    res = LevenbergMarquardt(backend="kernel").solve(
        IKProblem(iiwa7, targets), generator=torch.Generator().manual_seed(1)
    )
    assert res.success_rate >= 0.99
    pose = iiwa7.fk_pose(res.q)
    cos = (pose[:, :3, 2] * targets[:, 3:]).sum(dim=1)
    assert bool((torch.rad2deg(torch.acos(cos.clamp(-1, 1)))[res.success] < 1.0).all())
    # the solutions differ from q_true's orientation about the axis: the axis alone was asked
    ref_pose = iiwa7.fk_pose(q_true)
    angle_x = torch.acos((pose[:, :3, 0] * ref_pose[:, :3, 0]).sum(dim=1).clamp(-1, 1))
    assert float(angle_x.max()) > 0.1


def test_callback_replays_the_history_per_target(iiwa7):
    _, targets = _targets(iiwa7, 8, "position", seed=16)
    for backend in ("kernel", "torch"):
        seen = []
        solver = LevenbergMarquardt(
            max_iters=10, retries=[2], backend=backend,
            callback=lambda it, err_mm, seen=seen: seen.append((it, tuple(err_mm.shape))),
        )  # fmt: skip
        res = solver.solve(IKProblem(iiwa7, targets), generator=torch.Generator().manual_seed(1))
        assert [it for it, _ in seen] == list(range(len(seen)))
        assert all(shape == (8,) for _, shape in seen)
        assert len(seen) == res.history_mm.shape[0]


def test_solve_api_threads_env_is_validated(iiwa7, monkeypatch):
    monkeypatch.setenv("IKML_NUM_THREADS", "zero")
    with pytest.raises(ValueError, match="IKML_NUM_THREADS"):
        kernels.threads_for(10)
    monkeypatch.setenv("IKML_NUM_THREADS", "3")
    assert kernels.threads_for(10) == 3
    assert kernels.threads_for(10, requested=1) == 1
    monkeypatch.delenv("IKML_NUM_THREADS")
    assert kernels.threads_for(10) == 1
    assert kernels.threads_for(10_000) == kernels.physical_cores()


def test_compiled_code_is_cached_on_disk(tmp_path):
    """A second process loads the kernels from the cache instead of compiling them."""
    code = (
        "import time, torch, ikml; from ikml.solvers import LevenbergMarquardt as LM; "
        "r = ikml.load_robot('iiwa7'); p = ikml.IKProblem(r, r.fk(r.sample_q(2))); "
        "t = time.perf_counter(); LM(backend='kernel').solve(p); "
        "print(time.perf_counter() - t)"
    )
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path)}
    first = float(subprocess.run([sys.executable, "-c", code], env=env, check=True,
                                 capture_output=True, text=True).stdout)  # fmt: skip
    assert any(tmp_path.rglob("*.nbi")), "no numba cache index was written"
    second = float(subprocess.run([sys.executable, "-c", code], env=env, check=True,
                                  capture_output=True, text=True).stdout)  # fmt: skip
    assert second < first / 2


def test_large_batches_on_the_torch_path_run_in_chunks(iiwa7, monkeypatch):
    import ikml.solvers.search as search

    monkeypatch.setattr(search, "CHUNK_TARGETS", 40)
    _, targets = _targets(iiwa7, 100, "position", seed=17)
    res = LevenbergMarquardt(backend="torch").solve(
        IKProblem(iiwa7, targets, history=True), generator=torch.Generator().manual_seed(0)
    )
    assert res.q.shape == (100, 7) and res.success_rate >= 0.99
    assert res.history_mm.shape[1] == 100
    torch.testing.assert_close(res.history_mm[-1], res.err_mm)


def test_solve_api_uses_the_kernel_and_numpy_targets(iiwa7):
    _, targets = _targets(iiwa7, 20, "position", seed=18)
    res = ikml.solve(np.asarray(targets), method="lm", seed=3)
    assert res.success_rate == 1.0 and res.q.shape == (20, 7)


def test_one_pass_sincos_is_within_an_ulp_of_libm():
    import math

    from ikml.kernels.chain import sincos

    rng = np.random.default_rng(0)
    quarter = np.arange(-40, 41) * (math.pi / 2)  # the quadrant edges, and beside them
    xs = np.concatenate([
        rng.uniform(-4.0, 4.0, 20_000),  # joint angles
        rng.uniform(-1e4, 1e4, 2_000),  # angles a Newton step may pass through before the wrap
        quarter, np.nextafter(quarter, np.inf), np.nextafter(quarter, -np.inf),
        [0.0, -0.0, 1e-300, math.pi, -math.pi],
    ])  # fmt: skip
    got = np.array([sincos(float(x)) for x in xs])
    want = np.stack([np.sin(xs), np.cos(xs)], axis=1)
    np.testing.assert_allclose(got, want, rtol=0, atol=4.5e-16)  # 2 ulp of 1


def test_compiled_code_calls_compiled_code_of_its_own_file_only():
    """numba's disk cache checks only the defining file's timestamp: a cached function calling a
    compiled function of another file would keep that file's old code after an edit."""
    import importlib

    from numba.core.dispatcher import Dispatcher

    for name in ("chain", "newton", "tree", "mlp"):
        module = importlib.import_module(f"ikml.kernels.{name}")
        own = [
            f for f in vars(module).values()
            if isinstance(f, Dispatcher) and f.py_func.__module__ == module.__name__
        ]  # fmt: skip
        for fn in own:
            for ref in fn.py_func.__code__.co_names:
                callee = fn.py_func.__globals__.get(ref)
                if isinstance(callee, Dispatcher):
                    assert callee.py_func.__module__ == module.__name__, (
                        f"{module.__name__}.{fn.__name__} calls compiled "
                        f"{callee.py_func.__module__}.{ref}"
                    )
    from ikml.kernels import chain

    assert any(f.py_func.__name__ == "_solve_range" for f in vars(chain).values()
               if isinstance(f, Dispatcher))  # fmt: skip
