"""drake_svgd.pictures: the pair plot of any program's particles, the iiwa's particle set
ghosted in Meshcat and the acrobot's trajectories as paths of its tip, exported as pages that
a headless Chromium draws."""
import base64
import os
import re
import shutil
import signal
import subprocess

import msgpack  # Meshcat's command encoding (the test extra)
import numpy as np
import pytest
from matplotlib.image import imread
from pydrake.geometry import SceneGraph, Sphere, StartMeshcat
from pydrake.math import RigidTransform
from pydrake.multibody.inverse_kinematics import InverseKinematics
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph, CoulombFriction
from pydrake.multibody.tree import RevoluteJoint, SpatialInertia
from pydrake.solvers import MathematicalProgram
from pydrake.symbolic import Variable
from pydrake.systems.framework import DiagramBuilder

from drake_svgd import SvgdOptions, SvgdSolver
from drake_svgd.pictures import (
    PATH_COLOURS,
    export_meshcat_html,
    kinematic_trajectory_configurations,
    show_configurations_in_meshcat,
    show_paths_in_meshcat,
)
from drake_svgd.problems.arm_ik import EE_FRAME, build_arm_scene
from drake_svgd.problems.drake_programs import build
from drake_svgd.result import SvgdResult


def distinct_colours(image: np.ndarray) -> int:
    """How many RGB colours an image (floats in [0, 1]) holds, at 8 bits per channel."""
    rgb = np.round(255 * image[..., :3]).astype(np.int64).reshape(-1, 3)
    return len(np.unique(rgb @ np.array([1 << 16, 1 << 8, 1])))


# --- pair plot ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def plane():
    """A Gaussian on the plane sum(x) = 1 in 5 variables x and one y (default Solve)."""
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(5, "x")
    y = prog.NewContinuousVariables(1, "y")
    z = prog.decision_variables()
    prog.AddQuadraticCost(2.0 * np.eye(6), np.zeros(6), z)
    prog.AddLinearConstraint(np.ones((1, 5)), [1.0], [1.0], x)
    prog.AddBoundingBoxConstraint(-3, 3, z)
    result = SvgdSolver().Solve(prog, None, SvgdOptions(num_particles=30, alpha=2.0, seed=0))
    return result, x, y


def test_pair_plot_of_the_first_variables_by_default(plane, tmp_path):
    result, x, y = plane
    path = tmp_path / "pairs.png"
    fig = result.plot(path=path)
    # Four variables: 4 histograms and 6 scatter plots below the diagonal.
    assert len(fig.axes) == 4 * 5 // 2
    assert [ax.get_xlabel() for ax in fig.axes if ax.get_xlabel()] == [
        "x(0)", "x(1)", "x(2)", "x(3)"]
    image = imread(path)
    assert image.shape[0] > 400 and distinct_colours(image) > 50
    # Each scatter plot holds every particle at its coordinates.
    scatter = fig.axes[1]  # row 1, column 0: x(1) against x(0)
    np.testing.assert_array_equal(scatter.collections[0].get_offsets(),
                                  result.particles[:, [0, 1]])


def test_pair_plot_of_named_variables(plane):
    result, x, y = plane
    assert len(result.plot([y[0], x[2]]).axes) == 3
    assert len(result.plot("y").axes) == 1
    fig = result.plot(["x", "y(0)"])  # all of x, then y(0)
    assert len(fig.axes) == 6 * 7 // 2
    assert fig.axes[-1].get_xlabel() == "y(0)"
    assert len(result.plot(max_variables=2).axes) == 3


def test_a_loaded_result_plots_its_variables_found_by_name(plane, tmp_path):
    result, x, y = plane
    result.save(tmp_path / "plane.npz")
    loaded = SvgdResult.load(tmp_path / "plane.npz")
    fig = loaded.plot([x[1], y[0]])
    assert [ax.get_xlabel() for ax in fig.axes if ax.get_xlabel()] == ["x(1)", "y(0)"]
    np.testing.assert_array_equal(fig.axes[1].collections[0].get_offsets(),
                                  result.particles[:, [1, 5]])


def test_pair_plot_of_something_not_in_the_program_is_an_error(plane):
    result, *_ = plane
    with pytest.raises(ValueError, match=r"'w\(0\)' is not a variable of the program"):
        result.plot(["w(0)"])
    with pytest.raises(ValueError, match="'stranger' is not a decision variable"):
        result.plot([Variable("stranger")])
    with pytest.raises(TypeError, match="pydrake Variables or variable names"):
        result.plot([3])
    with pytest.raises(ValueError, match="`variables` is empty"):
        result.plot([])
    with pytest.raises(ValueError, match="`max_variables` must be an int >= 1"):
        result.plot(max_variables=0)


# --- Meshcat ----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def arm():
    """IK of the iiwa (models/iiwa14) over the table: hand origin in a 10 cm box in front of
    the robot, a quadratic cost about q = 0, a default Solve of 8 particles."""
    builder = DiagramBuilder()
    plant, scene_graph = build_arm_scene(builder)
    diagram = builder.Build()
    context = plant.CreateDefaultContext()
    ik = InverseKinematics(plant, context, with_joint_limits=True)
    ik.AddPositionConstraint(plant.GetFrameByName(EE_FRAME), np.zeros(3), plant.world_frame(),
                             [0.45, -0.2, 0.45], [0.55, 0.2, 0.55])
    prog = ik.get_mutable_prog()
    prog.AddQuadraticErrorCost(np.eye(7), np.zeros(7), ik.q())
    result = SvgdSolver().Solve(prog, None, SvgdOptions(num_particles=8, alpha=1.0, seed=0))
    return result, plant, scene_graph, ik, diagram


def page_commands(html: str):
    """The Meshcat commands a ``StaticHtml`` page replays: msgpack bytes, base64 in the
    page's ``data:`` URLs."""
    payloads = re.findall(r"data:application/octet-binary;base64,([A-Za-z0-9+/=]+)", html)
    return [base64.b64decode(p) for p in payloads]


def test_meshcat_shows_the_particles_as_ghosts_over_the_fixed_scene(arm, tmp_path):
    result, plant, scene_graph, ik, _ = arm
    path = tmp_path / "ghosts.html"
    meshcat = result.show_in_meshcat(plant, scene_graph, num_shown=4, path=path)
    for i in range(4):
        assert meshcat.HasPath(f"/particles/{i}/iiwa14/iiwa_link_7/0")
    assert not meshcat.HasPath("/particles/4")
    # Welded to the world: drawn once.
    assert meshcat.HasPath("/particles/fixed/table/table_top/0")
    assert meshcat.HasPath("/particles/fixed/iiwa14/iiwa_link_0/0")
    assert not meshcat.HasPath("/particles/0/iiwa14/iiwa_link_0")
    commands = page_commands(path.read_text())
    drawn = [c for c in commands if b"set_object" in c and b"/particles/" in c]
    # 4 ghosts of the 10 moving geometries of links 1-7, and the base and the table once.
    assert len(drawn) == 4 * 10 + 2
    ghost = [c for c in drawn if b"/particles/3/iiwa14/iiwa_link_7/0" in c]
    assert len(ghost) == 1 and b"transparent\xc3" in ghost[0]  # msgpack true
    table = [c for c in drawn if b"/particles/fixed/table/table_top/0" in c]
    assert len(table) == 1 and b"transparent\xc2" in table[0]  # msgpack false
    # The same drawing with the positions named.
    again = result.show_in_meshcat(plant, scene_graph, positions=ik.q(), num_shown=2,
                                   meshcat=meshcat)
    assert again is meshcat and not meshcat.HasPath("/particles/2")


def test_meshcat_on_a_program_without_the_plant_is_an_error(arm, plane):
    result, plant, scene_graph, ik, _ = arm
    other, *_ = plane
    with pytest.raises(ValueError, match="6 decision variables and the plant 7 positions"):
        other.show_in_meshcat(plant, scene_graph)
    with pytest.raises(TypeError, match="`plant` must be a pydrake MultibodyPlant"):
        result.show_in_meshcat(None, scene_graph)
    with pytest.raises(ValueError, match="no geometry registered with this `scene_graph`"):
        result.show_in_meshcat(plant, SceneGraph())
    with pytest.raises(ValueError, match="the plant's 7 positions, got 3"):
        result.show_in_meshcat(plant, scene_graph, positions=ik.q()[:3])
    with pytest.raises(ValueError, match="`positions`: 'stranger' is not a decision variable"):
        result.show_in_meshcat(plant, scene_graph, positions=[Variable("stranger")])
    with pytest.raises(ValueError, match="`num_shown` must be an int >= 1"):
        result.show_in_meshcat(plant, scene_graph, num_shown=0)
    with pytest.raises(ValueError, match=r"`configurations` must be \(n >= 1, 7\)"):
        show_configurations_in_meshcat(plant, scene_graph, np.zeros((2, 3)))
    with pytest.raises(ValueError, match=r"`opacity` must be in \(0, 1\]"):
        show_configurations_in_meshcat(plant, scene_graph, np.zeros(7), opacity=0.0)


def pendulum(with_geometry: bool):
    """A one-joint plant whose only geometry (if any) is a collision sphere on the bob."""
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlantSceneGraph(builder, 0.0)
    bob = plant.AddRigidBody("bob", SpatialInertia.SolidSphereWithMass(1.0, 0.1))
    plant.AddJoint(RevoluteJoint("pin", plant.world_frame(), bob.body_frame(), [0, 1, 0]))
    if with_geometry:
        plant.RegisterCollisionGeometry(bob, RigidTransform([0, 0, -1.0]), Sphere(0.1),
                                        "bob", CoulombFriction(0.5, 0.5))
    plant.Finalize()
    return plant, scene_graph


def test_a_plant_without_illustration_geometry_is_drawn_from_its_collision_geometry():
    plant, scene_graph = pendulum(with_geometry=True)
    meshcat = show_configurations_in_meshcat(plant, scene_graph, [[0.0], [1.0]])
    assert meshcat.HasPath("/particles/0/DefaultModelInstance/bob/0")
    assert meshcat.HasPath("/particles/1/DefaultModelInstance/bob/0")
    plant, scene_graph = pendulum(with_geometry=False)
    with pytest.raises(ValueError, match="no illustration or proximity geometry"):
        show_configurations_in_meshcat(plant, scene_graph, [[0.0]], meshcat)


CHROMIUM = shutil.which("chromium")


def screenshot(html: str, png: str, profile: str, timeout: float = 240.0) -> None:
    """Headless Chromium's screenshot of a local page, offline (nothing fetched)."""
    command = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
               "--no-first-run", "--disable-background-networking",
               "--disable-component-update", "--disable-sync", f"--user-data-dir={profile}",
               f"--screenshot={png}", "--window-size=800,600", f"file://{html}"]
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                               start_new_session=True)
    try:
        _, err = process.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(process.pid, signal.SIGKILL)  # the browser and its helper processes
        process.communicate()
        raise
    assert os.path.exists(png), err.decode(errors="replace")[-2000:]


@pytest.mark.slow
@pytest.mark.skipif(CHROMIUM is None, reason="needs Debian's chromium (apt-get install "
                                             "chromium)")
def test_the_exported_page_draws_the_robot_in_chromium(arm, tmp_path):
    result, plant, scene_graph, *_ = arm
    html = tmp_path / "ghosts.html"
    result.show_in_meshcat(plant, scene_graph, num_shown=6, path=html)
    png = tmp_path / "ghosts.png"
    screenshot(str(html), str(png), str(tmp_path / "profile"))
    image = imread(png)[..., :3]
    assert image.shape == (600, 800, 3)
    # Meshcat's empty scene is a grey gradient with a thin axes triad: ~550 distinct colours
    # and ~120 warm pixels (red clearly above blue) in this window. The iiwa's orange links
    # and the table, shaded and overlapping, give thousands of each.
    colours = distinct_colours(image)
    warm = (image[..., 0] - image[..., 2] > 0.2) & (image[..., 0] > image[..., 1])
    assert colours > 2000, colours
    assert warm.sum() > 3000, warm.sum()


# --- end-effector paths -----------------------------------------------------------------------
#: The acrobot's tip: the end of its 2.1 m lower link, in the link's frame. (Acrobot.sdf's
#: "hand" frame has no attached_to, so SDFormat attaches it to the canonical base_link: it
#: never moves.)
TIP = np.array([0.0, 0.0, -2.1])


@pytest.fixture(scope="module")
def acrobot():
    """drake_programs' acrobot_obstacle (KinematicTrajectoryOptimization around a box),
    solved with 6 particles from its own starts (~2 s)."""
    program = build("acrobot_obstacle")
    trajopt, _, diagram, _, plant, _ = program.keepalive
    scene_graph = diagram.GetSubsystemByName("scene_graph")
    starts = program.draw_starts(6, np.random.default_rng(0))
    result = SvgdSolver().Solve(program.prog, starts, SvgdOptions(
        num_particles=6, alpha=program.alpha, seed=0))
    return result, program, trajopt, plant, scene_graph


def page_lines(html: str):
    """Every line a ``StaticHtml`` page draws: {Meshcat path: (3, T) vertices (float32)}."""
    lines = {}
    for command in page_commands(html):
        if b"set_object" not in command:
            continue
        message = msgpack.unpackb(command, strict_map_key=False,
                                  ext_hook=lambda code, data: data)
        if message["object"]["object"]["type"] != "Line":
            continue
        buffer = message["object"]["geometries"][0]["data"]["attributes"]["position"]["array"]
        lines[message["path"]] = np.frombuffer(buffer, dtype="<f4").reshape(-1, 3).T
    return lines


def tip_positions(plant, configurations: np.ndarray) -> np.ndarray:
    """The tip's world positions (3, T) at each configuration (T, 2), by CalcPointsPositions."""
    context = plant.CreateDefaultContext()
    frame, out = plant.GetFrameByName("lower_link"), []
    for q in configurations:
        plant.SetPositions(context, q)
        out.append(plant.CalcPointsPositions(context, frame, TIP[:, None],
                                             plant.world_frame()).ravel())
    return np.array(out).T


def test_each_path_is_a_line_through_the_frames_world_positions(acrobot, tmp_path):
    _, _, _, plant, scene_graph = acrobot
    # Three swings up, the elbow held at 0, +1 and -1 rad; 25 configurations each.
    paths = np.stack([np.linspace([0.0, 0.0], [np.pi, e], 25) for e in (0.0, 1.0, -1.0)])
    meshcat = show_paths_in_meshcat(plant, scene_graph, paths, plant.GetFrameByName(
        "lower_link"), point=TIP)
    html = tmp_path / "paths.html"
    html.write_text(meshcat.StaticHtml())
    lines = page_lines(html.read_text())
    assert sorted(lines) == ["/paths/0", "/paths/1", "/paths/2"]
    for i in range(3):
        np.testing.assert_allclose(lines[f"/paths/{i}"], tip_positions(plant, paths[i]),
                                   rtol=0, atol=1e-6)
    # The first path swings the straight arm: its tip stays 3.1 m from the shoulder.
    np.testing.assert_allclose(np.linalg.norm(lines["/paths/0"][[0, 2]], axis=0), 3.1,
                               atol=1e-6)
    # Welded to the world, drawn once: the acrobot's base and the collision-only obstacle.
    assert meshcat.HasPath("/paths/fixed/Acrobot/base_link/0")
    assert meshcat.HasPath("/paths/fixed/WorldModelInstance/world/0")
    assert not meshcat.HasPath("/paths/robot")
    # A frame by name (its origin: the elbow, 1 m out) and the robot ghosted at path 1's end,
    # the earlier drawing deleted.
    show_paths_in_meshcat(plant, scene_graph, paths[:2], "lower_link", meshcat, highlight=1)
    assert not meshcat.HasPath("/paths/2")
    assert meshcat.HasPath("/paths/robot/Acrobot/lower_link/0")
    assert not meshcat.HasPath("/paths/robot/Acrobot/base_link")
    lines = page_lines(meshcat.StaticHtml())
    np.testing.assert_allclose(np.linalg.norm(lines["/paths/1"][[0, 2]], axis=0), 1.0,
                               atol=1e-6)
    ghost = [c for c in page_commands(meshcat.StaticHtml())
             if b"set_object" in c and b"/paths/robot/Acrobot/lower_link/0" in c]
    assert len(ghost) == 1 and b"transparent\xc3" in ghost[0]


def test_the_particle_paths_are_the_best_trajectory_and_far_apart_others(acrobot, tmp_path):
    result, program, trajopt, plant, scene_graph = acrobot
    configurations = kinematic_trajectory_configurations(trajopt, num_samples=30)
    Q = configurations(result.particles)
    assert Q.shape == (6, 30, 2)
    # The helper's B-spline is Drake's own: the best particle's reconstructed trajectory at
    # times s * duration.
    spline = trajopt.ReconstructTrajectory(result.ToMathematicalProgramResult(program.prog))
    times = np.linspace(0.0, spline.end_time(), 30)
    np.testing.assert_allclose(Q[result.best_index], np.array(
        [spline.value(t).ravel() for t in times]), rtol=0, atol=1e-9)
    # Start hanging, end upright: every particle is feasible.
    np.testing.assert_allclose(Q[:, 0], 0.0, atol=1e-5)
    np.testing.assert_allclose(Q[:, -1], [[np.pi, 0.0]] * 6, atol=1e-5)
    html = tmp_path / "particle_paths.html"
    meshcat = result.show_paths_in_meshcat(plant, scene_graph, configurations, "lower_link",
                                           num_shown=4, path=html, point=TIP)
    lines = page_lines(html.read_text())
    assert sorted(lines) == [f"/paths/{i}" for i in range(4)]
    np.testing.assert_allclose(lines["/paths/0"], tip_positions(plant, Q[result.best_index]),
                               rtol=0, atol=1e-6)
    # Each other line is the tip's path of a different particle.
    tips = [tip_positions(plant, q) for q in Q]
    shown = [int(np.argmin([np.abs(lines[f"/paths/{i}"] - t).max() for t in tips]))
             for i in range(4)]
    assert len(set(shown)) == 4 and shown[0] == result.best_index
    for i, k in enumerate(shown):
        np.testing.assert_allclose(lines[f"/paths/{i}"], tips[k], rtol=0, atol=1e-6)
    assert meshcat.HasPath("/paths/robot/Acrobot/upper_link/0")  # the best one's end


def test_bad_paths_and_frames_are_errors(acrobot):
    result, _, trajopt, plant, scene_graph = acrobot
    paths = np.zeros((2, 5, 2))
    meshcat = show_paths_in_meshcat(plant, scene_graph, paths[0], "lower_link")  # one path
    with pytest.raises(ValueError, match=r"`paths` must be \(n >= 1, T >= 2, 2\).*\(2, 5, 3\)"):
        show_paths_in_meshcat(plant, scene_graph, np.zeros((2, 5, 3)), "lower_link", meshcat)
    with pytest.raises(ValueError, match=r"`paths` must be \(n >= 1, T >= 2, 2\)"):
        show_paths_in_meshcat(plant, scene_graph, np.zeros((2, 1, 2)), "lower_link", meshcat)
    bad = paths.copy()
    bad[1, 3, 0] = np.nan
    with pytest.raises(ValueError, match=r"`paths` must be finite; paths \[1\] are not"):
        show_paths_in_meshcat(plant, scene_graph, bad, "lower_link", meshcat)
    with pytest.raises(ValueError, match="no frame named 'gripper'.*lower_link"):
        show_paths_in_meshcat(plant, scene_graph, paths, "gripper", meshcat)
    other, _ = pendulum(with_geometry=True)
    with pytest.raises(ValueError, match="'bob' is a frame of another plant"):
        show_paths_in_meshcat(plant, scene_graph, paths, other.GetFrameByName("bob"), meshcat)
    with pytest.raises(TypeError, match="`frame` must be a Frame of the plant"):
        show_paths_in_meshcat(plant, scene_graph, paths, 3, meshcat)
    with pytest.raises(ValueError, match="`point` must be 3 finite coordinates"):
        show_paths_in_meshcat(plant, scene_graph, paths, "lower_link", meshcat, point=[0, 1])
    with pytest.raises(ValueError, match=r"`highlight` must be a path's index in \[0, 2\)"):
        show_paths_in_meshcat(plant, scene_graph, paths, "lower_link", meshcat, highlight=2)
    with pytest.raises(ValueError, match="`line_width` must be a positive number"):
        show_paths_in_meshcat(plant, scene_graph, paths, "lower_link", meshcat, line_width=0)
    with pytest.raises(TypeError, match="`plant` must be a pydrake MultibodyPlant"):
        show_paths_in_meshcat(None, scene_graph, paths, "lower_link", meshcat)
    # The result's entry: what `configurations` gives is checked against the particles.
    with pytest.raises(ValueError, match=r"map the \(6, 21\) particles to \(6, T >= 2, 2\) "
                                         r"configurations, got shape \(6, 2\)"):
        result.show_paths_in_meshcat(plant, scene_graph, lambda X: X[:, :2], "lower_link",
                                     meshcat=meshcat)
    with pytest.raises(TypeError, match="`configurations` must be a function"):
        result.show_paths_in_meshcat(plant, scene_graph, paths, "lower_link", meshcat=meshcat)
    with pytest.raises(ValueError, match="`num_shown` must be an int >= 1"):
        result.show_paths_in_meshcat(plant, scene_graph, kinematic_trajectory_configurations(
            trajopt), "lower_link", num_shown=0, meshcat=meshcat)
    with pytest.raises(ValueError, match="`num_samples` must be an int >= 2"):
        kinematic_trajectory_configurations(trajopt, num_samples=1)
    with pytest.raises(ValueError, match=r"the particles must be \(n, 21\)"):
        kinematic_trajectory_configurations(trajopt)(np.zeros((3, 4)))


@pytest.mark.slow
@pytest.mark.skipif(CHROMIUM is None, reason="needs Debian's chromium (apt-get install "
                                             "chromium)")
def test_the_exported_paths_page_draws_the_coloured_paths_in_chromium(acrobot, tmp_path):
    result, _, trajopt, plant, scene_graph = acrobot
    html = tmp_path / "paths.html"
    result.show_paths_in_meshcat(plant, scene_graph, kinematic_trajectory_configurations(
        trajopt), "lower_link", num_shown=4, path=html, point=TIP)
    png = tmp_path / "paths.png"
    screenshot(str(html), str(png), str(tmp_path / "profile"))
    image = imread(png)[..., :3]
    assert image.shape == (600, 800, 3)
    # The same Meshcat page with nothing drawn, as the background to beat: grey but for its
    # axes triad (~200 saturated pixels, none of the path colours here).
    empty_html = tmp_path / "empty.html"
    export_meshcat_html(StartMeshcat(), str(empty_html))
    empty_png = tmp_path / "empty.png"
    screenshot(str(empty_html), str(empty_png), str(tmp_path / "profile_empty"))
    empty = imread(empty_png)[..., :3]

    def colour_counts(picture):
        return [int((np.abs(picture - np.array(rgb)).max(axis=-1) < 0.1).sum())
                for rgb in PATH_COLOURS[:4]]

    # Four coloured paths (1-3 px wide) add some 500 saturated pixels over the background's.
    saturated = [int((p.max(axis=-1) - p.min(axis=-1) > 0.25).sum()) for p in (image, empty)]
    assert saturated[0] > saturated[1] + 300, saturated
    # Each path's colour is on the page and not on the empty one. Paths of particles in one
    # homotopy class overlap and the one drawn later covers the other (here the best path
    # is mostly under the second: 9 pixels of its colour against 68-167 of the others').
    per_colour, background = colour_counts(image), colour_counts(empty)
    assert all(c > b for c, b in zip(per_colour, background)), (per_colour, background)
    assert sum(per_colour) > sum(background) + 100, (per_colour, background)
