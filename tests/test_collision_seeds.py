"""Learned seeds that know about self-collision (issue 24, part 4): the ``refined`` loss's
optional term ``self_collision_weight`` x mean over the heads of relu(``self_collision_margin_m``
- d_self(head)) [m], its hinge against the sphere model, its gradient, that it changes nothing
when off, that training with it leaves fewer heads in self-collision, its options and their
checkpoints."""

from __future__ import annotations

import functools
import json
import math

import lightning as L
import pytest
import torch
from conftest import needs_robots
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate

from ikml.collision.pack import collision_model
from ikml.files import file_sha256
from ikml.models.base import (
    TrainData,
    content_sha256,
    load_predictor,
    pose_features,
    read_meta,
    save_checkpoint,
)
from ikml.models.ffnn import FFNNPredictor
from ikml.models.losses import (
    limit_penalty,
    refined_errors,
    refined_loss,
    self_collision_hinge,
    self_collision_penalty,
)
from ikml.models.training import FFNNModule, RowsDataModule
from ikml.registry import conf_dir

pytestmark = pytest.mark.usefixtures("one_thread")


def _data(robot, n: int, seed: int) -> TrainData:
    q = robot.sample_q(n, torch.Generator().manual_seed(seed))
    pos = robot.fk(q)
    m = n - n // 10
    return TrainData(pos[:m], q[:m], pos[m:], q[m:])


def _net(**kw) -> FFNNPredictor:
    adam = functools.partial(torch.optim.Adam, lr=0.003)
    return FFNNPredictor("net", [32, 32], loss="refined", inputs="pose", hypotheses=4,
                         refine_steps=2, batch_size=256, optimizer=adam, **kw)  # fmt: skip


def _colliding(robot, n: int) -> torch.Tensor:
    """n joint vectors within the limits whose sphere models penetrate themselves, deepest
    first (iiwa7_std: about 1 in 2000 uniform draws)."""
    q = robot.sample_q(40000, torch.Generator().manual_seed(5))
    d = collision_model(robot).self_distances(robot, q)
    order = d.argsort()[:n]
    assert bool((d[order] < 0).all())
    return q[order]


def _d_self(robot, q: torch.Tensor) -> torch.Tensor:
    """The oracle: `CollisionModel.self_distances` (pytorch-kinematics FK)."""
    return collision_model(robot).self_distances(robot, q)


# ----------------------------------------------------------------------------- the hinge
def _check_hinge_is_the_sphere_models(robot, q: torch.Tensor) -> None:
    hinge = self_collision_hinge(robot)
    for margin in (0.0, 0.01, 0.05):
        a = q.clone().requires_grad_(True)
        got = hinge(a, margin)
        got.sum().backward()
        b = q.clone().requires_grad_(True)
        want = torch.relu(margin - _d_self(robot, b))
        want.sum().backward()
        assert bool((want > 0).any()) and (margin > 0 or bool((want == 0).any()))
        torch.testing.assert_close(got, want.detach(), atol=1e-12, rtol=0)
        torch.testing.assert_close(a.grad, b.grad, atol=1e-10, rtol=0)
    # float32 in, float32 out (the nets' dtype), distances in float64 inside
    q32 = q.float().requires_grad_(True)
    out = hinge(q32, 0.01)
    assert out.dtype == torch.float32
    out.sum().backward()
    assert q32.grad.dtype == torch.float32 and bool(torch.isfinite(q32.grad).all())


def test_the_hinge_is_the_sphere_models_value_and_gradient(iiwa7_std):
    """Exact against relu(margin - CollisionModel.self_distances), colliding rows and free ones
    (the broad phase skips only pairs that cannot come within the margin)."""
    q = torch.cat([_colliding(iiwa7_std, 8), iiwa7_std.sample_q(500, torch.Generator())])
    _check_hinge_is_the_sphere_models(iiwa7_std, q)


@needs_robots
def test_the_hinge_is_the_sphere_models_on_the_panda():
    """The Panda: URDF spheres, the hand and fingers past the flange, many pairs."""
    from ikml.robot import load_robot

    panda = load_robot("panda")
    _check_hinge_is_the_sphere_models(panda, panda.sample_q(400, torch.Generator().manual_seed(1)))


def test_a_gradient_step_on_the_term_pushes_a_colliding_configuration_apart(iiwa7_std):
    q = _colliding(iiwa7_std, 6).requires_grad_(True)
    before = _d_self(iiwa7_std, q.detach())
    term = self_collision_hinge(iiwa7_std)(q, 0.01)
    assert bool((term > 0.01).all())  # in collision: relu(margin - d) > margin
    term.sum().backward()
    step = q.grad / q.grad.norm(dim=1, keepdim=True)  # 0.01 rad along the steepest descent
    after = _d_self(iiwa7_std, q.detach() - 0.01 * step)
    assert bool((after > before).all())
    # the same through the loss host: the mean over every head's clamped seed
    module = _net(self_collision_weight=1.0).build(_data(iiwa7_std, 300, 0), iiwa7_std)
    seeds = q.detach().float()[:, None].repeat(1, 2, 1).requires_grad_(True)  # (6, 2, 7)
    penalty = self_collision_penalty(module, seeds, 0.01)
    torch.testing.assert_close(penalty, term.detach().float().mean(), atol=1e-6, rtol=0)
    penalty.backward()
    moved = seeds.detach() - 0.01 * seeds.grad / seeds.grad.norm(dim=2, keepdim=True)
    assert bool((_d_self(iiwa7_std, moved[:, 0].double()) > before).all())


# ----------------------------------------------------------------------------- the loss
def _batch(robot, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    q = robot.sample_q(64, torch.Generator().manual_seed(seed))
    return pose_features(robot.fk_pose(q)).float(), q.float()


def _module(robot, data, **kw) -> FFNNModule:
    torch.manual_seed(0)
    return _net(**kw).build(data, robot)


def test_the_loss_with_weight_zero_is_the_plain_refined_loss_bit_for_bit(iiwa7_std):
    data = _data(iiwa7_std, 300, 1)
    plain = _module(iiwa7_std, data)  # the defaults: no term
    off = _module(iiwa7_std, data, self_collision_weight=0.0, self_collision_margin_m=0.5)
    x, q = _batch(iiwa7_std, 2)
    # heads put in collision, so that a term would have something to add
    with torch.no_grad():
        for m in (plain, off):
            m.net.layers[-1].bias[:7] = m.encode_q(_colliding(iiwa7_std, 1)[0].float())
    z = plain.net(plain.in_norm.encode(x))
    torch.testing.assert_close(z, off.net(off.in_norm.encode(x)), atol=0, rtol=0)
    a, b = refined_loss(plain, z, q, x), refined_loss(off, z.clone(), q, x)
    assert a.dtype == torch.float32 and torch.equal(a, b)
    # the loss as it was written before the term, op for op
    hp = plain.hparams
    err_0, err_k, q_seed = refined_errors(plain, z, x)
    win = err_k.detach().argmin(dim=1, keepdim=True)
    want = err_k.gather(1, win).mean() + hp.seed_weight * err_0.gather(1, win).mean()
    want = want + hp.mean_weight * err_k.mean()
    want = want + hp.limit_weight * limit_penalty(q_seed.reshape(-1, 7), plain.limits)
    assert torch.equal(a, want)
    # the gradients too
    ga = torch.autograd.grad(refined_loss(plain, z, q, x), z)[0]
    gb = torch.autograd.grad(refined_loss(off, z, q, x), z)[0]
    assert torch.equal(ga, gb)
    # on: the same loss + the weight x the penalty of every head
    on = _module(iiwa7_std, data, self_collision_weight=2.0, self_collision_margin_m=0.05)
    with_term = refined_loss(on, z, q, x)
    penalty = self_collision_penalty(on, on.heads(z), 0.05)
    assert float(penalty.detach()) > 0
    torch.testing.assert_close(with_term, a + 2.0 * penalty, atol=1e-6, rtol=1e-6)


def test_training_with_the_term_leaves_fewer_heads_in_self_collision(iiwa7_std):
    """Every head starts in one colliding configuration; the same run (same data, seed and
    initial weights) with the term and without: with it, fewer raw heads of held-out targets
    self-collide and the term itself is lower."""
    data = _data(iiwa7_std, 3000, 2)
    start = _colliding(iiwa7_std, 1)[0].float()
    poses = iiwa7_std.fk_pose(iiwa7_std.sample_q(400, torch.Generator().manual_seed(99)))
    share, term, logged = {}, {}, {}
    for weight in (0.0, 1.0):
        net = _net(self_collision_weight=weight)
        torch.manual_seed(0)
        module = net.build(data, iiwa7_std)
        with torch.no_grad():
            last = module.net.layers[-1]
            last.weight.mul_(0.1)
            last.bias.copy_(module.encode_q(start).repeat(4))
        trainer = L.Trainer(max_epochs=2, logger=False, enable_checkpointing=False,
                            enable_progress_bar=False, enable_model_summary=False,
                            num_sanity_val_steps=0)  # fmt: skip
        dm = RowsDataModule(data, 256, seed=0, inputs="pose", robot=iiwa7_std)
        trainer.fit(module, datamodule=dm)
        net.module = module.eval()
        heads = iiwa7_std.clamp(net.predict_many(poses, 4).reshape(-1, 7))
        d = _d_self(iiwa7_std, heads)
        share[weight] = float((d < 0).double().mean())
        term[weight] = float(torch.relu(0.01 - d).mean())
        logged[weight] = trainer.callback_metrics.get("val/self_collision_pct")
    assert share[0.0] > 0.02  # without the term, heads stay in the colliding basin
    assert share[1.0] < 0.5 * share[0.0]
    assert term[1.0] < 0.5 * term[0.0]
    # validation logs the share where the term is on (only there: it costs a collision pass)
    assert logged[0.0] is None and logged[1.0] is not None
    assert 0.0 <= float(logged[1.0]) <= 100.0


# ----------------------------------------------------------------------------- the options
@pytest.mark.parametrize(
    "key, value",
    [
        ("self_collision_weight", -0.1),
        ("self_collision_weight", float("nan")),
        ("self_collision_weight", math.inf),
        ("self_collision_weight", "1"),
        ("self_collision_weight", True),
        ("self_collision_margin_m", -0.1),
        ("self_collision_margin_m", 2.0),
        ("self_collision_margin_m", float("nan")),
        ("self_collision_margin_m", None),
    ],
)
def test_bad_values_are_refused_naming_the_option(key, value):
    with pytest.raises(ValueError, match=key):
        FFNNPredictor("x", [8], loss="refined", **{key: value})
    with pytest.raises(ValueError, match=key):
        FFNNModule([8], "torch.nn.SiLU", [0.0] * 3, [1.0] * 3, [0.0] * 7, [1.0] * 7,
                   [[-1.0, 1.0]] * 7, loss="refined", **{key: value})  # fmt: skip


def test_the_term_needs_the_refined_loss():
    for loss in ("mse", "fk"):
        with pytest.raises(ValueError, match=r"self_collision_weight=0\.5 needs loss='refined'"):
            FFNNPredictor("x", [8], loss=loss, self_collision_weight=0.5)
    FFNNPredictor("x", [8], loss="fk", self_collision_weight=0.0)  # off: any loss


def test_checkpoints_keep_the_options_and_old_ones_load_with_the_term_off(iiwa7_std, tmp_path):
    data = _data(iiwa7_std, 300, 3)
    net = _net(self_collision_weight=0.25, self_collision_margin_m=0.02)
    net.module = net.build(data, iiwa7_std)
    info = {"kind": "ffnn", "class": "ikml.models.ffnn.FFNNPredictor",
            "robot_hash": iiwa7_std.hash, "dof": 7}  # fmt: skip
    meta = save_checkpoint(net, tmp_path / "net", info)
    assert meta["init"]["self_collision_weight"] == 0.25
    assert meta["init"]["self_collision_margin_m"] == 0.02
    back = load_predictor(tmp_path / "net", iiwa7_std)
    assert back.self_collision_weight == 0.25 and back.self_collision_margin_m == 0.02
    assert back.module.hparams.self_collision_weight == 0.25
    # a checkpoint from before the term: neither key in meta.json nor in the hyper-parameters
    folder = tmp_path / "old"
    plain = _net()
    plain.module = plain.build(data, iiwa7_std)
    save_checkpoint(plain, folder, info)
    _, meta = read_meta(folder)
    file = folder / meta["file"]
    ckpt = torch.load(file, weights_only=True)
    for key in ("self_collision_weight", "self_collision_margin_m"):
        meta["init"].pop(key)
        ckpt["hyper_parameters"].pop(key)
    torch.save(ckpt, file)
    meta["file_sha256"] = file_sha256(file)
    meta["content_sha256"] = content_sha256(meta)
    (folder / "meta.json").write_text(json.dumps(meta))
    old = load_predictor(folder, iiwa7_std)
    assert old.self_collision_weight == 0.0 and old.module.hparams.self_collision_weight == 0.0
    # a checkpoint whose hyper-parameters hold a bad value is refused, naming it
    ckpt["hyper_parameters"]["self_collision_margin_m"] = 5.0
    torch.save(ckpt, file)
    meta["file_sha256"] = file_sha256(file)
    meta["content_sha256"] = content_sha256(meta)
    (folder / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="self_collision_margin_m"):
        load_predictor(folder, iiwa7_std)


def test_the_pose_config_declares_the_term_off_and_passes_it_on():
    with initialize_config_dir(str(conf_dir()), version_base="1.3"):
        pose = compose("train", overrides=["model=ffnn_pose"]).model
        base = compose("train", overrides=["model=ffnn"]).model
        on = compose("train", overrides=["model=ffnn_pose", "model.self_collision_weight=0.5",
                                         "model.self_collision_margin_m=0.02"]).model  # fmt: skip
    for cfg in (pose, base):
        assert cfg.self_collision_weight == 0.0 and cfg.self_collision_margin_m == 0.01
    net = instantiate(on)
    assert net.self_collision_weight == 0.5 and net.self_collision_margin_m == 0.02
