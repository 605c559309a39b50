"""The viewer: a viser server on a free local port, driven through viser (server API and a
websocket client speaking viser's protocol, as the browser does), and a headless Chromium
screenshot that shows the arm."""

from __future__ import annotations

import asyncio
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir

from ikml.problem import IKProblem
from ikml.registry import conf_dir

viser = pytest.importorskip("viser", reason="the viewer needs pip install -e '.[view]'")

from ikml.view import ARM_RGB, BEST_EFFORT_RGB, build_viewer  # noqa: E402


def cfg_for(root: Path, *overrides: str):
    with initialize_config_dir(str(conf_dir()), version_base="1.3"):
        return compose(
            "view",
            overrides=[
                "view.port=0",
                "view.n_workspace_points=3000",
                "view.n_dataset_points=2000",
                f"paths.root_dir={root}",
                *overrides,
            ],
        )


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    """A root with the tiny dataset and a tree trained on it (for the dtnr hybrid)."""
    from ikml.train import train

    root = tmp_path_factory.mktemp("view_root")
    with initialize_config_dir(str(conf_dir()), version_base="1.3"):
        cfg = compose(
            "train",
            overrides=[
                "data=tiny",
                "model=tree",
                f"paths.root_dir={root}",
                f"paths.output_dir={root}/outputs/tree",
                "n_fitness_targets=500",
                "logger=none",
                "callbacks=none",
            ],
        )
    train(cfg)
    return root


@pytest.fixture
def lm_viewer(tmp_path):
    viewer = build_viewer(cfg_for(tmp_path, "solver=lm"))
    yield viewer
    viewer.close()


def client_send(port: int, messages) -> None:
    """Connect to the server as viser's browser client does (its protocol version, then its
    camera, which is what makes it a connected client) and send ``messages``."""
    import msgspec
    import websockets
    from viser import _messages as vm

    camera = vm.ViewerCameraMessage(
        wxyz=(1.0, 0.0, 0.0, 0.0),
        position=(2.0, -2.0, 1.0),
        fov=0.8,
        near=0.01,
        far=100.0,
        image_height=600,
        image_width=800,
        look_at=(0.0, 0.0, 0.3),
        up_direction=(0.0, 0.0, 1.0),
    )

    async def go():
        async with websockets.connect(
            f"ws://127.0.0.1:{port}",
            subprotocols=[f"viser-v{viser.__version__}"],
            max_size=None,
        ) as ws:

            async def drain():
                while True:
                    await ws.recv()

            reader = asyncio.create_task(drain())
            await asyncio.sleep(0.3)
            for message in [camera, *messages]:
                await ws.send(msgspec.msgpack.encode(message.as_serializable_dict()))
            await asyncio.sleep(0.5)
            reader.cancel()

    asyncio.run(go())


def test_set_target_solves_and_draws_the_solution(lm_viewer, iiwa7):
    target = iiwa7.fk(torch.tensor([[0.4, 0.8, -0.3, -1.1, 0.2, 0.7, 0.1]], dtype=torch.float64))[
        0
    ].numpy()
    sol = lm_viewer.set_target(target)
    assert sol.success and sol.err_mm < 1.0 and sol.iterations > 0 and sol.time_s > 0
    q = torch.as_tensor(sol.q)[None]
    assert np.linalg.norm(iiwa7.fk(q)[0].numpy() - target) < 1e-3
    assert bool(iiwa7.within_limits(q)[0])
    # the scene shows that q: the flange frame sits on the target, the joint sliders read q
    assert np.linalg.norm(np.asarray(lm_viewer.drawings.arm.frames[-1].position) - target) < 1e-3
    sliders = lm_viewer.panel.joint_sliders
    assert np.allclose([s.value for s in sliders], np.degrees(sol.q), atol=0.06)
    assert tuple(lm_viewer.drawings.arm.cylinders[0].color) == ARM_RGB
    assert np.allclose(lm_viewer.drawings.gizmo.position, target)
    assert "reached" in lm_viewer.panel.status_md.content
    assert f"{sol.iterations} iterations" in lm_viewer.panel.status_md.content
    assert not lm_viewer.drawings.gap.visible
    # the sliders are limited to the joint limits
    lim = np.degrees(iiwa7.limits.numpy())
    assert [(s.min, s.max) for s in lm_viewer.panel.joint_sliders] == [
        (round(lo, 1), round(hi, 1)) for lo, hi in lim
    ]


def test_unreachable_target_shows_the_best_effort_in_red(lm_viewer, iiwa7):
    far = iiwa7.shoulder_m.numpy() + np.array([1.5, 0.0, 0.0])
    sol = lm_viewer.set_target(far)
    assert not sol.success
    assert sol.err_mm > (1.5 - iiwa7.reach_m) * 1e3 - 1.0
    flange = iiwa7.fk(torch.as_tensor(sol.q)[None])[0].numpy()
    assert sol.err_mm == pytest.approx(np.linalg.norm(flange - far) * 1e3, rel=1e-6)
    assert all(tuple(c.color) == BEST_EFFORT_RGB for c in lm_viewer.drawings.arm.cylinders)
    assert lm_viewer.drawings.gap.visible
    assert np.allclose(np.asarray(lm_viewer.drawings.gap.points)[0], [flange, far], atol=1e-6)
    assert "unreachable" in lm_viewer.panel.status_md.content
    # it keeps working: a reachable target afterwards is solved and drawn in the normal colour
    back = lm_viewer.set_target(iiwa7.fk(iiwa7.sample_q(1, torch.Generator().manual_seed(2)))[0])
    assert back.success and tuple(lm_viewer.drawings.arm.cylinders[0].color) == ARM_RGB


def test_a_drag_from_a_client_is_solved_live(lm_viewer, iiwa7):
    from viser import _messages as vm

    target = iiwa7.fk(torch.tensor([[-0.5, 0.6, 0.4, -1.3, -0.2, 0.9, 0.0]], dtype=torch.float64))[
        0
    ].numpy()
    before = lm_viewer.solution.serial
    client_send(
        lm_viewer.port,
        [
            vm.TransformControlsDragStartMessage(name="/target"),
            vm.TransformControlsUpdateMessage(
                name="/target", wxyz=(1.0, 0.0, 0.0, 0.0), position=tuple(float(v) for v in target)
            ),
            vm.TransformControlsDragEndMessage(name="/target"),
        ],
    )
    sol = lm_viewer.wait_for(before)
    assert np.allclose(sol.target_m, target)
    assert sol.success
    assert np.linalg.norm(iiwa7.fk(torch.as_tensor(sol.q)[None])[0].numpy() - target) < 1e-3
    # a joint slider moved in the client moves the arm, and the target follows the flange
    slider = lm_viewer.panel.joint_sliders[0]
    before = lm_viewer.solution.serial
    client_send(lm_viewer.port, [vm.GuiUpdateMessage(slider._impl.uuid, {"value": 30.0})])
    sol = lm_viewer.wait_for(before)
    assert sol.q[0] == pytest.approx(np.radians(30.0)) and sol.iterations == 0
    flange = iiwa7.fk(torch.as_tensor(sol.q)[None])[0].numpy()
    assert np.allclose(lm_viewer.drawings.gizmo.position, flange, atol=1e-9)


def test_path_targets_start_and_end_at_the_target():
    from viser.transforms import SO3

    from ikml.view import path_targets

    target = np.array([0.4, -0.1, 0.3])
    circle = path_targets(target, None, "circle", 0.05, 21)
    assert circle.shape == (21, 3)
    assert np.allclose(circle[0], target) and np.allclose(circle[-1], target)
    centre = target + np.array([0.0, 0.0, 0.05])
    assert np.allclose(np.linalg.norm(circle - centre, axis=1), 0.05)  # on the circle
    assert np.allclose(circle[:, 0], target[0])  # in the y-z plane through the target
    line = path_targets(target, None, "line", 0.2, 41)
    assert np.allclose(line[:, [0, 2]], target[[0, 2]])
    assert line[:, 1].max() == pytest.approx(target[1] + 0.1)
    assert line[:, 1].min() == pytest.approx(target[1] - 0.1)
    wxyz = SO3.from_rpy_radians(0.3, -0.2, 1.0).wxyz
    poses = path_targets(target, wxyz, "circle", 0.05, 21)
    assert poses.shape == (21, 4, 4) and np.allclose(poses[:, :3, 3], circle)
    assert np.allclose(poses[:, :3, :3], SO3(np.asarray(wxyz)).as_matrix())
    for kwargs, match in (
        ({"shape": "square"}, "shape must be one of"),
        ({"size_m": 0.0}, "size_m must be"),
        ({"n_waypoints": 1}, "n_waypoints must be"),
    ):
        with pytest.raises(ValueError, match=match):
            path_targets(target, **kwargs)


def test_a_path_through_the_target_is_drawn_and_replayed(lm_viewer, iiwa7):
    from ikml.view.app import PATH_BROKEN_RGB, PATH_RGB

    q = torch.tensor([[0.4, 0.8, -0.3, -1.1, 0.2, 0.7, 0.1]], dtype=torch.float64)
    target = iiwa7.fk(q)[0].numpy()
    start = lm_viewer.set_target(target)
    res = lm_viewer.plan_path("circle", 0.05, 24)
    assert res.q.shape == (24, 7) and bool(res.success.all()) and not bool(res.flips.any())
    # the first waypoint is solved from the shown solution: the arm does not jump
    assert float(np.abs(res.q[0].numpy() - start.q).max()) < 0.3
    points = np.asarray(lm_viewer.drawings.path_line.points)
    assert points.shape == (23, 2, 3) and lm_viewer.drawings.path_line.visible
    assert np.allclose(points[0, 0], target) and np.allclose(points[1:, 0], points[:-1, 1])
    assert (np.asarray(lm_viewer.drawings.path_line.colors) == PATH_RGB).all()
    before = lm_viewer.solution.serial
    assert lm_viewer.replay(fps=1000.0) == 24
    sol = lm_viewer.solution
    assert sol.serial == before + 24 and np.allclose(sol.q, res.q[-1].numpy())
    # the drawn arm follows: its flange frame is on the last waypoint (the target again)
    assert np.linalg.norm(np.asarray(lm_viewer.drawings.arm.frames[-1].position) - target) < 1e-3
    # a bound no step meets: every step flagged, drawn red, never hidden
    broken = lm_viewer.plan_path("line", 0.3, 4, max_step_rad=1e-4)
    assert bool(broken.flips.all())
    assert (np.asarray(lm_viewer.drawings.path_line.colors) == PATH_BROKEN_RGB).all()
    with pytest.raises(ValueError, match="fps must be"):
        lm_viewer.replay(fps=0.0)


def test_the_path_button_solves_and_replays_from_a_client(lm_viewer, iiwa7):
    from viser import _messages as vm

    q = torch.tensor([[-0.5, 0.6, 0.4, -1.3, -0.2, 0.9, 0.0]], dtype=torch.float64)
    lm_viewer.set_target(iiwa7.fk(q)[0].numpy())
    before = lm_viewer.solution.serial
    button = lm_viewer.panel.path_button
    client_send(lm_viewer.port, [vm.GuiUpdateMessage(button._impl.uuid, {"value": True})])
    # the replay moves the arm through all 60 waypoints of the default circle
    sol = lm_viewer.wait_for(before + 59, timeout_s=60.0)
    assert lm_viewer.path is not None and lm_viewer.path.q.shape == (60, 7)
    assert "60/60 waypoints solved, 0 flips" in lm_viewer.panel.path_md.content
    assert sol.serial > before


def test_a_command_line_override_of_the_method_reaches_the_path_solve(tmp_path, monkeypatch, iiwa7):
    """Paths are solved by the viewer's own solver, as the command line built it: a method
    rebuilt by name would have lost ``solver.max_iters=3``."""
    import ikml.view.paths

    got = []

    def spy(*args, **kwargs):
        got.append(kwargs["method"])
        return real(*args, **kwargs)

    real = ikml.view.paths.solve_path
    monkeypatch.setattr(ikml.view.paths, "solve_path", spy)
    viewer = build_viewer(cfg_for(tmp_path, "solver=lm", "solver.max_iters=3"))
    try:
        assert viewer.solver.max_iters == 3
        q = torch.tensor([[0.4, 0.8, -0.3, -1.1, 0.2, 0.7, 0.1]], dtype=torch.float64)
        viewer.set_target(iiwa7.fk(q)[0].numpy())
        res = viewer.plan_path("circle", 0.05, 8)
        assert res.q.shape == (8, 7)
        assert len(got) == 1 and got[0] is viewer.solver and got[0].max_iters == 3
    finally:
        viewer.close()


def test_a_solver_that_is_no_method_by_name_solves_paths_too(iiwa7):
    from ikml.solvers.newton import LevenbergMarquardt
    from ikml.view import IKViewer

    with IKViewer(iiwa7, LevenbergMarquardt(name="my lm"), port=0,
                  target_m=np.array([0.45, 0.10, -0.35])) as viewer:  # fmt: skip
        assert not viewer.panel.path_button.disabled
        res = viewer.plan_path("line", 0.04, 6)
        assert bool(res.success.all()) and "6/6 waypoints solved" in viewer.panel.path_md.content


def test_full_pose_targets_use_the_gizmo_orientation(tmp_path, iiwa7):
    from viser.transforms import SO3

    viewer = build_viewer(cfg_for(tmp_path, "solver=lm", "view.full_pose=true"))
    try:
        assert not viewer.drawings.gizmo.disable_rotations
        pose = iiwa7.fk_pose(iiwa7.sample_q(1, torch.Generator().manual_seed(4)))[0].numpy()
        sol = viewer.set_target(pose[:3, 3], SO3.from_matrix(pose[:3, :3]).wxyz)
        assert sol.success and sol.rot_err_deg is not None and sol.rot_err_deg < 1.0
        got = iiwa7.fk_pose(torch.as_tensor(sol.q)[None])[0].numpy()
        angle = np.degrees(
            np.arccos(np.clip((np.trace(got[:3, :3].T @ pose[:3, :3]) - 1) / 2, -1, 1))
        )
        assert angle < 1.0
    finally:
        viewer.close()


def test_hybrid_shows_its_learned_seed_and_the_point_clouds(root, iiwa7):
    viewer = build_viewer(cfg_for(root, "hybrid=dtnr", "data=tiny"))
    try:
        target = iiwa7.fk(iiwa7.sample_q(1, torch.Generator().manual_seed(8)))[0].numpy()
        sol = viewer.set_target(target)
        tree = viewer.solver.stages[0]
        seed = tree.solve(IKProblem(iiwa7, torch.as_tensor(target)[None]))
        assert np.allclose(sol.seed_q, seed.q[0].numpy())
        assert sol.seed_err_mm == pytest.approx(float(seed.err_mm[0]))
        assert sol.success and sol.err_mm < sol.seed_err_mm
        assert all(c.opacity == pytest.approx(0.3) for c in viewer.drawings.seed_arm.cylinders)
        assert all(c.visible for c in viewer.drawings.seed_arm.cylinders)
        assert "learned seed (tree" in viewer.panel.seed_md.content
        assert "before refinement" in viewer.panel.seed_md.content
        # the seed drawing is at the seed's configuration
        seed_flange = iiwa7.fk(torch.as_tensor(sol.seed_q)[None])[0].numpy()
        assert np.allclose(viewer.drawings.seed_arm.joints[-1].position, seed_flange, atol=1e-6)
        # toggles: the dataset's reachable set is the dataset's positions
        from ikml.data import load_dataset

        with initialize_config_dir(str(conf_dir()), version_base="1.3"):
            data_cfg = compose("view", overrides=["data=tiny"]).data
        ds = load_dataset(iiwa7, data_cfg, root / "datasets")
        pos = torch.cat([ds.pos_train, ds.pos_test]).numpy().astype(np.float32)
        cloud = np.asarray(viewer.drawings.dataset_cloud.points, dtype=np.float32)
        assert cloud.shape == (2000, 3)
        drawings = viewer.drawings
        assert not drawings.dataset_cloud.visible and not drawings.workspace_cloud.visible
        viewer.show_dataset(True)
        viewer.show_workspace(True)
        assert viewer.drawings.dataset_cloud.visible and viewer.panel.show_dataset_gui.value
        assert viewer.drawings.workspace_cloud.visible and viewer.panel.show_workspace_gui.value
        dist = np.linalg.norm(cloud[:50, None, :] - pos[None, :, :], axis=-1).min(axis=1)
        assert dist.max() < 1e-3  # float16 transport rounds to about 0.5 mm
        shoulder = iiwa7.shoulder_m.numpy()
        ws = np.asarray(viewer.drawings.workspace_cloud.points, dtype=np.float64)
        assert np.linalg.norm(ws - shoulder, axis=1).max() <= iiwa7.reach_m + 2e-3
    finally:
        viewer.close()


def test_missing_dataset_disables_its_toggle_and_says_how_to_make_it(lm_viewer):
    assert lm_viewer.drawings.dataset_cloud is None
    assert lm_viewer.panel.show_dataset_gui.disabled
    assert "python -m ikml.generate" in (lm_viewer.panel.show_dataset_gui.hint or "")
    assert not lm_viewer.panel.show_seed_gui.value  # lm has no learned stage


def test_urdf_visuals_are_drawn_and_outside_names_refused(tmp_path, caplog):
    import trimesh

    pkg = tmp_path / "arm_pkg"
    (pkg / "urdf").mkdir(parents=True)
    (pkg / "meshes").mkdir()
    trimesh.creation.box(extents=(0.05, 0.05, 0.2)).export(pkg / "meshes" / "link.stl")
    secret = tmp_path / "secret.stl"
    trimesh.creation.box(extents=(1, 1, 1)).export(secret)
    text = (Path(__file__).parent / "data" / "arm7.urdf").read_text()
    text = text.replace(
        '<link name="l2"/>',
        (
            '<link name="l2"><visual><geometry><mesh filename="package://arm_pkg/meshes/link.stl"/>'
            "</geometry></visual></link>"
        ),
    )
    text = text.replace(
        '<link name="l3"/>',
        (
            '<link name="l3"><visual><geometry><mesh filename="../../secret.stl"/></geometry>'
            "</visual></link>"
        ),
    )
    text = text.replace(
        '<link name="l4"/>',
        (
            '<link name="l4"><visual><geometry><cylinder radius="0.03" length="0.2"/></geometry>'
            "</visual></link>"
        ),
    )
    (pkg / "urdf" / "arm.urdf").write_text(text)
    viewer = build_viewer(
        cfg_for(
            tmp_path,
            "solver=lm",
            "robot=urdf",
            f"robot.path={pkg / 'urdf' / 'arm.urdf'}",
            "robot.end_link=tool",
            "view.n_workspace_points=0",
        )
    )
    try:
        names = sorted(m.name for m in viewer.drawings.arm.meshes)
        assert names == ["/arm/frames/l2/visual0", "/arm/frames/l4/visual0"]
        assert "secret.stl" in caplog.text and "skipped" in caplog.text
        assert viewer.drawings.workspace_cloud is None and viewer.panel.show_workspace_gui.disabled
        assert viewer.solution.success
    finally:
        viewer.close()


# ---------------------------------------------------------------------- collision-aware viewing
# iiwa7 configurations in the table_shelf world (checked below, not assumed): link5 in the shelf
# or the table, link4's elbow housing (a joint sphere: link4 has no length of its own), the base
# hit by the folded arm (self-collision: the base is never checked against the world), and one
# clear of everything
Q_LINK5 = [-2.9, -1.1, -2.4, -0.4, -0.5, -1.2, 1.1]
Q_LINK4 = [-0.1, 1.6, 1.9, -1.9, -0.7, 1.6, -1.8]
Q_FOLDED = [0.0, 0.0, 0.0, -2.0, 0.0, -2.0, 0.0]
Q_FREE = [0.8, -1.6, 1.9, 1.8, 0.8, 1.0, 2.4]


@pytest.fixture(scope="module")
def shelf_viewer(tmp_path_factory):
    """A viewer solving with lm in the table_shelf world, self-collision on."""
    root = tmp_path_factory.mktemp("view_shelf")
    viewer = build_viewer(
        cfg_for(root, "solver=lm", "view.world=table_shelf", "view.self_collision=true")
    )
    yield viewer
    viewer.close()


def expected_colliding(viewer, q) -> set[str]:
    """The bodies closer than 0 to the world (per sphere, not world-exempt) or to a body paired
    with them (the collision model's pair distances): computed without the viewer's code."""
    from ikml.collision.pack import collision_model

    scene, robot = viewer.scene, viewer.robot
    qt = torch.tensor([q], dtype=torch.float64)
    centers, radii, body = scene.sphere_centers(qt)
    exempt = np.array([b.world_exempt for b in scene.bodies])[body]
    d = scene.world.distances(centers[0], radii).amin(dim=-1).numpy()
    out = {scene.bodies[b].name for b, x, ex in zip(body, d, exempt) if x < 0 and not ex}
    model = collision_model(robot)
    for (a, b), x in zip(model.pairs, model.pair_distances(robot, qt)[0].tolist()):
        if x < 0:
            out |= {model.body_names[a], model.body_names[b]}
    return out


def test_the_world_is_drawn_and_the_solver_avoids_it(shelf_viewer, iiwa7):
    from viser.transforms import SO3

    from ikml.collision.pack import as_world

    viewer = shelf_viewer
    world = as_world("table_shelf")
    drawing = viewer.drawings.world_drawing
    assert len(drawing.boxes) == len(world.boxes) == 9
    assert not drawing.spheres and not drawing.capsules and drawing.cloud is None
    assert len(drawing.handles) == 9 and all(h.visible for h in drawing.handles)
    for handle, box, row in zip(drawing.boxes, world.boxes, world.packed):
        assert np.allclose(handle.position, box["center"])
        assert np.allclose(handle.dimensions, box["size"])
        rot = SO3(np.asarray(handle.wxyz)).as_matrix()
        assert np.allclose(rot, row[11:20].reshape(3, 3), atol=1e-9)
    # the rotated box on the table: 0.4 rad about z
    box = drawing.boxes[7]
    assert np.allclose(box.position, [0.40, -0.42, 0.05]) and np.allclose(box.dimensions, 0.1)
    assert np.allclose(np.asarray(box.wxyz), [np.cos(0.2), 0.0, 0.0, np.sin(0.2)])
    # the viewer's solver keeps to the world and the links: a reachable target in front,
    # between the table and the shelf, is solved collision-free and says so
    target = iiwa7.fk(torch.tensor([Q_FREE], dtype=torch.float64))[0].numpy()
    sol = viewer.set_target(target)
    assert sol.success and sol.collision_free and sol.colliding == ()
    q = torch.as_tensor(sol.q)[None]
    assert float(viewer.scene.min_distances(q)[0]) >= 0.0
    assert sol.min_distance_m == pytest.approx(float(viewer.scene.min_distances(q)[0]), abs=1e-9)
    assert "reached" in viewer.panel.status_md.content
    assert f"min distance {1000 * sol.min_distance_m:.1f} mm · collision-free" in (
        viewer.panel.status_md.content
    )
    assert all(tuple(c.color) == ARM_RGB for c in viewer.drawings.arm.cylinders)
    # a path through it is solved against the same scene: every waypoint clear
    res = viewer.plan_path("line", 0.04, 6)
    assert bool(res.success.all())
    assert float(viewer.scene.min_distances(res.q.double()).min()) >= 0.0


def test_colliding_links_are_red_and_free_ones_are_not(shelf_viewer):
    from ikml.view import COLLISION_RGB
    from ikml.view.app import BASE_RGB
    from ikml.view.scene import JOINT_RGB

    viewer = shelf_viewer
    arm = viewer.drawings.arm
    starts = {arm.names[a]: i for i, (a, _) in enumerate(arm._segments)}
    joints = {arm.names[k]: i for i, k in enumerate(arm._joint_ids)}
    for q, link in ((Q_LINK5, "link5"), (Q_LINK4, "link4")):
        assert float(viewer.scene.min_distances(torch.tensor([q], dtype=torch.float64))[0]) < 0
        assert expected_colliding(viewer, q) == {link}
        sol = viewer.set_joints(q)
        assert sol.colliding == (link,) and not sol.collision_free and not sol.success
        assert sol.min_distance_m < 0
        assert "colliding" in viewer.panel.status_md.content
        assert f"min distance {1000 * sol.min_distance_m:.1f} mm · colliding" in (
            viewer.panel.status_md.content
        )
        red = [i for i, c in enumerate(arm.cylinders) if tuple(c.color) == COLLISION_RGB]
        red_joints = [i for i, j in enumerate(arm.joints) if tuple(j.color) == COLLISION_RGB]
        if link in starts:  # a link with a length: its capsule
            assert red == [starts[link]] and red_joints == []
        else:  # a housing at a joint: that joint's sphere
            assert red == [] and red_joints == [joints[link]]
        # the rest of the arm in its usual colours (the target is met: q was set by hand)
        assert all(tuple(arm.cylinders[i].color) == ARM_RGB
                   for i in range(len(arm.cylinders)) if i not in red)  # fmt: skip
        assert tuple(viewer.drawings.base_disc.color) == BASE_RGB
    # folded onto its base: self-collision, the base disc (the root body) red too
    assert expected_colliding(viewer, Q_FOLDED) >= {"base", "link5"}
    sol = viewer.set_joints(Q_FOLDED)
    assert set(sol.colliding) == expected_colliding(viewer, Q_FOLDED)
    assert tuple(viewer.drawings.base_disc.color) == COLLISION_RGB
    assert tuple(arm.cylinders[starts["link5"]].color) == COLLISION_RGB
    # a free configuration: nothing red
    assert expected_colliding(viewer, Q_FREE) == set()
    sol = viewer.set_joints(Q_FREE)
    assert sol.colliding == () and sol.collision_free and sol.success and sol.min_distance_m > 0
    assert all(tuple(c.color) == ARM_RGB for c in arm.cylinders)
    assert all(tuple(j.color) == JOINT_RGB for j in arm.joints)
    assert tuple(viewer.drawings.base_disc.color) == BASE_RGB
    assert "collision-free" in viewer.panel.status_md.content


def test_the_collision_spheres_toggle_shows_spheres_that_follow_the_arm(shelf_viewer):
    from viser import _messages as vm

    from ikml.view import COLLISION_RGB
    from ikml.view.scene import SPHERE_RGB

    viewer = shelf_viewer
    viewer.set_joints(Q_FREE)
    viewer.show_collision_spheres(False)
    assert not viewer.panel.show_spheres_gui.disabled
    if viewer.drawings.collision_spheres is None:  # nothing built before they are first shown
        assert not viewer.panel.show_spheres_gui.value
    # the checkbox, ticked in a client, builds and shows them at the shown q
    client_send(viewer.port, [vm.GuiUpdateMessage(viewer.panel.show_spheres_gui._impl.uuid,
                                                  {"value": True})])  # fmt: skip
    for _ in range(200):
        spheres = viewer.drawings.collision_spheres
        if spheres is not None and spheres.spheres[0].visible:
            break
        import time

        time.sleep(0.05)
    spheres = viewer.drawings.collision_spheres.spheres
    centers, radii, body = viewer.scene.sphere_centers(torch.tensor([Q_FREE], dtype=torch.float64))
    assert len(spheres) == centers.shape[1] == 34
    assert all(s.visible for s in spheres)
    assert np.allclose([s.position for s in spheres], centers[0].numpy(), atol=1e-9)
    assert np.allclose([s.radius for s in spheres], radii.numpy())
    assert all(tuple(s.color) == SPHERE_RGB for s in spheres)
    # they follow the arm; the colliding link's spheres turn red
    sol = viewer.set_joints(Q_LINK5)
    centers, _, body = viewer.scene.sphere_centers(torch.tensor([Q_LINK5], dtype=torch.float64))
    assert np.allclose([s.position for s in spheres], centers[0].numpy(), atol=1e-9)
    names = [viewer.scene.bodies[b].name for b in body]
    assert [tuple(s.color) == COLLISION_RGB for s in spheres] == [n == "link5" for n in names]
    assert sol.colliding == ("link5",)
    viewer.show_collision_spheres(False)
    assert not any(s.visible for s in spheres) and not viewer.panel.show_spheres_gui.value
    viewer.set_joints(Q_FREE)  # hidden spheres stay where they were
    assert np.allclose([s.position for s in spheres], centers[0].numpy(), atol=1e-9)


def test_every_kind_of_obstacle_from_a_yaml_file_is_drawn(tmp_path):
    from viser.transforms import SO3

    (tmp_path / "w.yaml").write_text(
        "boxes: [{center: [0.5, 0.3, 0.1], size: [0.1, 0.2, 0.3], rpy: [0.3, -0.2, 0.5]}]\n"
        "spheres: [{center: [0.6, -0.3, 0.7], radius: 0.05}]\n"
        "capsules: [{a: [0.7, 0.5, 0.0], b: [0.7, 0.5, 0.6], radius: 0.03}]\n"
        "points: [[-0.4, 0.4, 0.4], [-0.4, 0.41, 0.4], [-0.4, -0.4, 0.4]]\n"
        "point_radius_m: 0.02\n"
    )
    viewer = build_viewer(
        cfg_for(
            tmp_path, "solver=lm", f"view.world={tmp_path / 'w.yaml'}", "view.n_workspace_points=0"
        )
    )
    try:
        world, drawing = viewer.world, viewer.drawings.world_drawing
        (box,), (sphere,) = drawing.boxes, drawing.spheres
        rot = SO3(np.asarray(box.wxyz)).as_matrix()
        assert np.allclose(rot, world.packed[0, 11:20].reshape(3, 3), atol=1e-9)
        assert np.allclose(sphere.position, [0.6, -0.3, 0.7]) and sphere.radius == 0.05
        ((cylinder, end_a, end_b),) = drawing.capsules
        assert np.allclose(cylinder.position, [0.7, 0.5, 0.3]) and cylinder.height == 0.6
        assert cylinder.radius == end_a.radius == end_b.radius == 0.03
        axis = SO3(np.asarray(cylinder.wxyz)).as_matrix()[:, 2]
        assert np.allclose(axis, [0, 0, 1])
        assert np.allclose(end_a.position, [0.7, 0.5, 0.0])
        assert np.allclose(end_b.position, [0.7, 0.5, 0.6])
        cloud = np.asarray(drawing.cloud.points, dtype=np.float64)
        assert cloud.shape == world.cloud_spheres[:, :3].shape  # one point per sphere
        assert np.allclose(cloud, world.cloud_spheres[:, :3], atol=1e-3)
        assert drawing.cloud.point_size == pytest.approx(0.04)
        assert len(drawing.handles) == 1 + 1 + 3 + 1
        assert viewer.solution.min_distance_m is not None  # world only: no self-collision
        assert len(viewer.scene.pairs) == 0
    finally:
        viewer.close()


def test_no_world_builds_and_computes_nothing_of_it(lm_viewer):
    assert lm_viewer.world is None and lm_viewer.scene is None
    assert lm_viewer.drawings.world_drawing is None and lm_viewer.drawings.collision_spheres is None
    assert lm_viewer.panel.show_spheres_gui.disabled and not lm_viewer.panel.show_spheres_gui.value
    sol = lm_viewer.solution
    assert sol.min_distance_m is None and sol.collision_free is None and sol.colliding == ()
    assert "min distance" not in lm_viewer.panel.status_md.content
    with pytest.raises(ValueError, match="no collision scene"):
        lm_viewer.show_collision_spheres(True)


def test_a_bad_world_is_a_clear_error_and_leaves_no_server(tmp_path):
    import threading

    before = set(threading.enumerate())
    with pytest.raises(ValueError, match=r"view\.world: unknown world 'nope'; conf/world has \["):
        build_viewer(cfg_for(tmp_path, "solver=lm", "view.world=nope"))
    with pytest.raises(ValueError, match=r"view\.world: world file not found"):
        build_viewer(cfg_for(tmp_path, "solver=lm", f"view.world={tmp_path / 'no.yaml'}"))
    assert not [t for t in threading.enumerate() if t not in before and t.is_alive()]


def test_missing_checkpoint_is_a_clear_error_and_leaves_no_server(tmp_path):
    import threading
    import time

    before = set(threading.enumerate())
    with pytest.raises(ValueError, match=r"python -m ikml\.train model=tree"):
        build_viewer(cfg_for(tmp_path, "hybrid=dtnr"))
    time.sleep(0.5)
    left = [t for t in threading.enumerate() if t not in before and t.is_alive()]
    assert not [t.name for t in left if not t.daemon]


@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        (["solver=lm", "view.port=70000"], "view.port must be an integer in 0..65535"),
        (["solver=lm", "view.target=[1,2]"], "view.target must be [x, y, z]"),
        (["hybrid=nope"], "unknown hybrid option 'nope'"),
        (["solver=lm", "view.host=not..a..host"], "view.host 'not..a..host' does not resolve"),
        (["solver=lm", "view.host=192.0.2.1"], "is not an address of this machine"),
        (["solver=lm", "view.world=nope"], "view.world: unknown world 'nope'; conf/world has"),
        (["solver=lm", "view.world=[1,2]"], "view.world must be a scene name of conf/world"),
        (["solver=lm", "view.self_collision=maybe"], "view.self_collision must be true or false"),
        (["solver=lm", "view.collision_margin_m=2"], "view.collision_margin_m must be a finite"),
    ],
)
def test_a_bad_command_line_is_one_line_before_anything_runs(args, fragment, capsys):
    from ikml import cli
    from ikml.view import validate

    def main():
        pytest.fail("the stage ran on a bad command line")

    with pytest.raises(SystemExit) as exc:
        cli.run(main, "view", "view", validate, argv=args)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("ikml.view: ") and fragment in err[0]


def test_entry_point_refuses_a_missing_method_in_one_line(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "ikml.view", "view.port=0"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode != 0 and "ikml.view: pick exactly one method" in proc.stderr
    assert "Traceback" not in proc.stderr


@pytest.mark.parametrize("host", ["not..a..host", "192.0.2.1"])
def test_entry_point_exits_on_a_host_it_cannot_serve(tmp_path, host):
    """A name that does not resolve, an address not of this machine: viser's server thread
    dies on them, and the stage must not wait for it."""
    try:
        proc = subprocess.run(
            [sys.executable, "-m", "ikml.view", "solver=lm", f"view.host={host}", "view.port=0"],
            cwd=tmp_path,
            capture_output=True,
            text=True,
            timeout=90,
        )
    except subprocess.TimeoutExpired:
        pytest.fail(f"python -m ikml.view view.host={host} did not exit")
    err = proc.stderr.strip().splitlines()
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert len(err) == 1 and err[0].startswith(f"ikml.view: view.host {host!r}"), err


def _arm_pixels(png: Path) -> tuple[int, float]:
    """(pixels of the arm's orange in the scene part of the shot, pixel standard deviation)."""
    from matplotlib.colors import rgb_to_hsv
    from PIL import Image

    img = np.asarray(Image.open(png).convert("RGB")).astype(float) / 255.0
    hsv = rgb_to_hsv(img[:, :780])  # the GUI panel is on the right
    hue_deg = 360.0 * hsv[..., 0]
    # the arm's orange (hue 26°) under any shading; not the best effort's red, nor the gizmo's
    orange = (hue_deg > 15) & (hue_deg < 40) & (hsv[..., 1] > 0.5) & (hsv[..., 2] > 0.3)
    return int(orange.sum()), float(255 * img.std())


@pytest.mark.skipif(
    shutil.which("chromium") is None, reason="needs Debian's chromium (apt-get install chromium)"
)
def test_headless_chromium_screenshot_shows_the_arm(lm_viewer, tmp_path):
    from ikml.figures.browser import screenshot

    url = f"http://127.0.0.1:{lm_viewer.port}/"
    for attempt in range(3):  # software WebGL on a busy machine can take longer to draw
        shot = screenshot(url, tmp_path / "arm.png", wait_text="Joints", settle_s=4.0 + 4 * attempt)
        n_arm, spread = _arm_pixels(shot)
        if n_arm > 2000:
            break
    assert spread > 10  # not blank (a white page: 0)
    assert n_arm > 2000
    lm_viewer.show_arm(False)
    hidden = screenshot(url, tmp_path / "no_arm.png", wait_text="Joints", settle_s=4.0)
    n_hidden, spread_hidden = _arm_pixels(hidden)
    assert spread_hidden > 10  # the grid and the GUI are still there
    assert n_hidden < 0.05 * n_arm  # the orange pixels were the arm
