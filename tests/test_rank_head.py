"""A net's ranking head (``model.rank_weight > 0``): M more outputs trained to predict each head's
log refined error, so a solver ranks the heads without their FK (``rank: learned``); its
checkpoints, its compiled and torch forward passes, the learned order in and out of the fused
call, and the clear errors around it."""

from __future__ import annotations

import lightning as L
import numpy as np
import pytest
import torch

from ikml.models.base import TrainData, load_predictor, save_checkpoint
from ikml.models.ffnn import FFNNPredictor
from ikml.models.losses import rank_target, refined_errors
from ikml.problem import IKProblem
from ikml.solvers import LevenbergMarquardt, Pipeline, PredictorSolver

HEADS = 4


def _net(**kw) -> FFNNPredictor:
    return FFNNPredictor("net", [32, 32], loss="refined", inputs="pose", hypotheses=HEADS,
                         refine_steps=2, batch_size=256, **kw)  # fmt: skip


def _fit(net: FFNNPredictor, robot, seed: int) -> FFNNPredictor:
    q = robot.sample_q(3000, torch.Generator().manual_seed(seed))
    pos = robot.fk(q)
    data = TrainData(pos[:2700], q[:2700], pos[2700:], q[2700:])
    trainer = L.Trainer(max_epochs=4, logger=False, enable_checkpointing=False,
                        enable_progress_bar=False, enable_model_summary=False,
                        num_sanity_val_steps=0)  # fmt: skip
    net.fit(data, robot=robot, trainer=trainer)
    return net


@pytest.fixture(scope="module")
def ranked_net(iiwa7) -> FFNNPredictor:
    return _fit(_net(rank_weight=0.1), iiwa7, 0)


def _poses(robot, n: int, seed: int) -> torch.Tensor:
    return robot.fk_pose(robot.sample_q(n, torch.Generator().manual_seed(seed)))


def _features(poses: torch.Tensor) -> torch.Tensor:
    return torch.cat([poses[:, :3, 3], poses[:, :3, 0], poses[:, :3, 1]], dim=1).float()


def test_the_ranking_head_is_m_more_outputs_and_survives_its_checkpoint(iiwa7, ranked_net,
                                                                        tmp_path):  # fmt: skip
    assert ranked_net.ranks
    assert ranked_net.module.net.layers[-1].out_features == HEADS * iiwa7.dof + HEADS
    plain = _net()
    assert not plain.ranks
    assert plain.build(_fit_data(iiwa7), iiwa7).net.layers[-1].out_features == HEADS * iiwa7.dof
    poses = _poses(iiwa7, 20, 1)
    heads, scores = ranked_net.predict_scored(poses)
    assert heads.shape == (20, HEADS, iiwa7.dof) and scores.shape == (20, HEADS)
    # the heads are the same with or without their scores, compiled or on torch
    torch.testing.assert_close(heads, ranked_net.predict_many(poses, HEADS), atol=0, rtol=0)
    module = ranked_net.module
    with torch.no_grad():
        z = module.net(module.in_norm.encode(_features(poses)))
        h_t, s_t = module.heads(z), module.rank_scores(z)
    torch.testing.assert_close(heads.float(), h_t, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(scores.float(), s_t, atol=1e-5, rtol=1e-5)
    h_np, s_np = ranked_net.host_predict_scored(poses.numpy()[:, :3, :])
    np.testing.assert_array_equal(h_np, heads.numpy())
    np.testing.assert_array_equal(s_np, scores.numpy())
    folder = tmp_path / "ranked"
    save_checkpoint(ranked_net, folder, {"kind": "ffnn", "class": "ikml.models.ffnn.FFNNPredictor",
                                         "robot_hash": iiwa7.hash, "dof": 7})  # fmt: skip
    again = load_predictor(folder, iiwa7)
    assert again.ranks
    h2, s2 = again.predict_scored(poses)
    torch.testing.assert_close(h2, heads, atol=0, rtol=0)
    torch.testing.assert_close(s2, scores, atol=0, rtol=0)


def _fit_data(robot) -> TrainData:
    q = robot.sample_q(200, torch.Generator().manual_seed(9))
    pos = robot.fk(q)
    return TrainData(pos[:180], q[:180], pos[180:], q[180:])


def test_the_learned_first_head_refines_better_than_a_head_at_random(iiwa7, ranked_net):
    """What the head learned: on held-out poses the head it ranks first has a lower refined
    error than the heads on average, and its scores follow the refined errors."""
    module = ranked_net.module
    module.robot = iiwa7
    poses = _poses(iiwa7, 512, 2)
    x = _features(poses)
    with torch.no_grad():
        z = module.net(module.in_norm.encode(x))
        _, err_k, _ = refined_errors(module, z, x)
        scores = module.rank_scores(z)
    first = err_k.gather(1, scores.argmin(dim=1, keepdim=True))[:, 0]
    assert float(first.median()) < float(err_k.median())
    target = rank_target(err_k)
    corr = torch.corrcoef(torch.stack([scores.flatten(), target.flatten()]))[0, 1]
    assert float(corr) > 0.05  # (a 4-epoch net: informative, far from perfect)


def _unfused(pipe: Pipeline) -> Pipeline:
    twin = Pipeline(pipe.stages, name=pipe.name)
    twin._fused = False
    return twin


@pytest.mark.parametrize("hand_on", [1, HEADS])
def test_learned_ranking_orders_by_the_scores_in_and_out_of_the_fused_call(iiwa7, ranked_net,
                                                                            hand_on):  # fmt: skip
    stage = PredictorSolver(ranked_net, name="net", n_samples=HEADS, hand_on=hand_on,
                            rank="learned")  # fmt: skip
    poses = _poses(iiwa7, 64, 3)
    # the stage alone: its candidates are the clamped heads in the order of their scores
    res = stage.solve(IKProblem(iiwa7, poses))
    heads, scores = ranked_net.predict_scored(poses)
    order = torch.argsort(scores, dim=1, stable=True)
    want = iiwa7.clamp(heads.gather(1, order[..., None].expand(-1, -1, iiwa7.dof)))
    torch.testing.assert_close(res.q, want[:, 0], atol=0, rtol=0)
    if hand_on > 1:
        torch.testing.assert_close(res.candidates, want, atol=0, rtol=0)
    # not by FK: the FK ranking picks another first head on some targets
    by_fk = PredictorSolver(ranked_net, name="net", n_samples=HEADS, rank="fk")
    assert bool((by_fk.solve(IKProblem(iiwa7, poses)).q != res.q).any(dim=1).any())
    # rank="auto" (the default) takes the net's own ranking where it has one
    auto = PredictorSolver(ranked_net, name="net", n_samples=HEADS, hand_on=hand_on)
    torch.testing.assert_close(auto.solve(IKProblem(iiwa7, poses)).q, res.q, atol=0, rtol=0)
    # predicted, ranked and refined in one compiled call: the stage-by-stage result exactly
    lm = LevenbergMarquardt(seeds_per_round=1, seed_round_iters=3)
    pipe = Pipeline([stage, lm])
    for b in (1, 7, 64):
        problem = IKProblem(iiwa7, poses[:b])
        a = pipe.solve(problem, generator=torch.Generator().manual_seed(4))
        c = _unfused(pipe).solve(problem, generator=torch.Generator().manual_seed(4))
        assert list(a.stage_times_s) == ["0:net+1:lm"]
        assert list(c.stage_times_s) == ["0:net", "1:lm"]
        for field in ("q", "err_mm", "rot_err_deg", "success", "iterations"):
            torch.testing.assert_close(getattr(a, field), getattr(c, field), atol=0, rtol=0)


def test_learned_ranking_refuses_what_cannot_rank(iiwa7, ranked_net):
    plain = _fit(_net(), iiwa7, 5)
    poses = _poses(iiwa7, 4, 6)
    stage = PredictorSolver(plain, name="plain", n_samples=HEADS, rank="learned")
    with pytest.raises(ValueError, match="rank_weight > 0"):
        stage.solve(IKProblem(iiwa7, poses))
    with pytest.raises(ValueError, match="rank_weight > 0"):
        Pipeline([stage, LevenbergMarquardt()]).solve(IKProblem(iiwa7, poses))
    with pytest.raises(ValueError, match="ranking head"):
        plain.predict_scored(poses)
    # auto falls back to the FK ranking
    auto = PredictorSolver(plain, name="plain", n_samples=HEADS).solve(IKProblem(iiwa7, poses))
    by_fk = PredictorSolver(plain, name="plain", n_samples=HEADS, rank="fk")
    torch.testing.assert_close(auto.q, by_fk.solve(IKProblem(iiwa7, poses)).q, atol=0, rtol=0)
    with pytest.raises(ValueError, match="rank must be one of"):
        PredictorSolver(ranked_net, n_samples=HEADS, rank="score")
    with pytest.raises(ValueError, match="jitter_rad = 0"):
        PredictorSolver(ranked_net, n_samples=HEADS, jitter_rad=0.1, rank="learned")
    with pytest.raises(ValueError, match="rank_weight"):
        FFNNPredictor("x", [8], loss="refined", inputs="pose", hypotheses=1, rank_weight=0.1)
    with pytest.raises(ValueError, match="rank_weight"):
        FFNNPredictor("x", [8], loss="fk", rank_weight=0.1)
    with pytest.raises(ValueError, match="rank_weight"):
        FFNNPredictor("x", [8], loss="refined", hypotheses=2, rank_weight=-1.0)


def test_auto_ranks_by_fk_in_a_collision_scene(ranked_net):
    """In a scene the FK ranking puts colliding heads last, which the learned one cannot:
    rank="auto" takes the FK ranking there, rank="learned" its own all the same."""
    import ikml
    from ikml.collision.pack import collision_scene

    robot = ikml.load_robot("iiwa7_std")
    scene = collision_scene(robot, robot, "table_shelf", True, 0.005)
    problem = IKProblem(robot, _poses(robot, 32, 8), scene=scene)
    auto = PredictorSolver(ranked_net, name="net", n_samples=HEADS).solve(problem)
    by_fk = PredictorSolver(ranked_net, name="net", n_samples=HEADS, rank="fk").solve(problem)
    learned = PredictorSolver(ranked_net, name="net", n_samples=HEADS, rank="learned")
    torch.testing.assert_close(auto.q, by_fk.q, atol=0, rtol=0)
    assert bool((learned.solve(problem).q != by_fk.q).any())
