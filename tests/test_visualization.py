"""Readable pictures: Meshcat HTML opens framed on the task, diagram pictures hide unused ports."""

import base64
import re
import shutil
import struct

import numpy as np
import pytest
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource

from gamp_drake.systems import add_panda
from gamp_drake.systems.visualization import (camera_pose_for, diagram_graphviz, diagram_picture,
                                              draw_trace, export_html, frame_camera, hide_unused_ports)

# A letter-sized trace on the table in front of the Panda (metres).
TRACE = np.column_stack([0.46 + 0.1 * np.cos(np.linspace(0, 5, 50)),
                         0.05 + 0.08 * np.sin(np.linspace(0, 5, 50)), np.full(50, 0.34)])


def meshcat_commands(html: str) -> list[bytes]:
    """The msgpack commands StaticHtml inlines as base64 data: URLs."""
    return [base64.b64decode(b) for b in
            re.findall(r'data:application/octet-binary;base64,([A-Za-z0-9+/=]+)', html)]


def trailing_vector(command: bytes) -> np.ndarray:
    """The 3-vector `value` that ends a set_property / set_target command (msgpack float64s)."""
    tail = command[command.rindex(b"value") + len(b"value"):]
    assert tail[0] == 0x93 and len(tail) == 28 and tail[1::9] == b"\xcb\xcb\xcb"
    return np.array([struct.unpack(">d", tail[2 + 9 * i:10 + 9 * i])[0] for i in range(3)])


def camera_in_html(html: str):
    """(camera position, target) of the last camera commands, in Drake's z-up world frame."""
    commands = meshcat_commands(html)
    positions = [c for c in commands if b"/Cameras/default/rotated/<object>" in c and b"position" in c]
    targets = [c for c in commands if b"set_target" in c]
    to_world = lambda v: np.array([v[0], -v[2], v[1]])  # three.js is y-up: (x, z, -y)
    return to_world(trailing_vector(positions[-1])), to_world(trailing_vector(targets[-1]))


@pytest.fixture(scope="module")
def meshcat():
    from pydrake.geometry import Meshcat
    return Meshcat()


def test_camera_pose_fits_the_points_from_the_front_and_above():
    camera, target = camera_pose_for(TRACE)
    np.testing.assert_allclose(target, 0.5 * (TRACE.min(0) + TRACE.max(0)))
    view = camera - target
    assert view[0] > 0 and view[1] < 0 and view[2] > 0  # in front of the robot, to its right, above
    radius = 0.5 * np.linalg.norm(TRACE.max(0) - TRACE.min(0))
    # The bounding sphere (with the margin) fills the 75° vertical field of view, no more.
    np.testing.assert_allclose(np.linalg.norm(view) * np.sin(np.radians(37.5)), 1.2 * radius)
    # More to show, farther away.
    wider = np.vstack([TRACE, [[0.0, 0.0, 0.0]]])
    assert np.linalg.norm(np.subtract(*camera_pose_for(wider))) > np.linalg.norm(view)
    # A single point still gets a finite, non-degenerate view.
    camera, target = camera_pose_for([[0.5, 0.0, 0.3]])
    assert 0.05 < np.linalg.norm(camera - target) < 1.0
    with pytest.raises(ValueError, match="no finite points"):
        camera_pose_for(np.full((3, 3), np.nan))


def test_exported_html_opens_framed_on_the_points(meshcat, tmp_path):
    meshcat.Delete()
    draw_trace(meshcat, "pen", TRACE)
    plain = export_html(meshcat, tmp_path / "plain.html").read_text()
    framed_path = export_html(meshcat, tmp_path / "framed.html", frame=TRACE)
    framed = framed_path.read_text()
    assert framed != plain
    camera, target = camera_in_html(framed)
    expected_camera, expected_target = camera_pose_for(TRACE)
    np.testing.assert_allclose(target, expected_target, atol=1e-9)
    np.testing.assert_allclose(camera, expected_camera, atol=1e-9)
    # frame_camera directly gives the same commands and reports what it set.
    got_camera, got_target = frame_camera(meshcat, TRACE)
    np.testing.assert_allclose(got_target, expected_target)
    np.testing.assert_allclose(camera_in_html(meshcat.StaticHtml())[0], got_camera, atol=1e-9)


def test_draw_trace_rejects_points_that_are_not_n_by_3(meshcat):
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        draw_trace(meshcat, "flat", TRACE[:, :2])


@pytest.fixture(scope="module")
def panda_diagram():
    builder = DiagramBuilder()
    plant, _ = AddMultibodyPlantSceneGraph(builder, 0.001)
    panda = add_panda(plant)
    plant.Finalize()
    source = builder.AddSystem(ConstantVectorSource(np.zeros(7)))
    builder.Connect(source.get_output_port(), plant.get_actuation_input_port(panda.model))
    return builder.Build()


def port_labels(dot: str) -> list[str]:
    """The names in the port cells (the grey spacer cells have none)."""
    return [re.sub(r"<[^>]+>", "", body) for body in
            re.findall(r'<TD PORT="[uy]\d+"[^>]*>(.*?)</TD>', dot, re.S) if body.strip()]


def test_diagram_graphviz_keeps_connected_ports_and_hides_the_rest(panda_diagram):
    default = panda_diagram.GetGraphvizString(max_depth=2)
    readable = diagram_graphviz(panda_diagram)
    before, after = port_labels(default), port_labels(readable)
    plant = panda_diagram.GetSubsystemByName("plant")
    assert len(before) == plant.num_input_ports() + plant.num_output_ports() + 3 + 1 == 36
    # The plant keeps the 4 ports wired to SceneGraph and the source; SceneGraph 3, the source 1.
    assert len(after) == 4 + 3 + 1
    assert "contact_results" in before and "contact_results" not in after
    for connected in ("panda::panda_actuation", "geometry_query", "geometry_pose", "query", "y0"):
        assert connected in after
    # The plant is split into an input and an output node, each saying how much it hides.
    assert "(split)" not in default and re.search(r"\w+in \[shape=none", readable)
    assert "(split)" in readable and re.search(r"\d+ unused ports hidden", readable)
    # Every port an edge uses is still a cell of its node.
    edges = "\n".join(line for line in readable.splitlines() if "->" in line)
    for node, port in re.findall(r"(\w+):([uy]\d+)", edges):
        block = re.search(rf"^{node} \[shape=none.*?>\];$", readable, re.M | re.S)
        assert f'PORT="{port}"' in block.group(0)
    assert diagram_graphviz(panda_diagram, hide_unused=False).count("contact_results") == 1


def test_a_plant_inside_a_subdiagram_is_split_and_keeps_its_exported_ports():
    from pydrake.systems.primitives import Gain
    inner_builder = DiagramBuilder()
    plant, _ = AddMultibodyPlantSceneGraph(inner_builder, 0.001)
    panda = add_panda(plant)
    plant.Finalize()
    inner_builder.ExportInput(plant.get_actuation_input_port(panda.model), "torque")
    inner_builder.ExportOutput(plant.get_state_output_port(panda.model), "state")
    inner = inner_builder.Build()
    inner.set_name("robot")
    builder = DiagramBuilder()
    builder.AddSystem(inner)
    source = builder.AddSystem(ConstantVectorSource(np.zeros(7)))
    gain = builder.AddSystem(Gain(1.0, 14))
    builder.Connect(source.get_output_port(), inner.GetInputPort("torque"))
    builder.Connect(inner.GetOutputPort("state"), gain.get_input_port())
    readable = diagram_graphviz(builder.Build())
    assert readable.count("(split)") == 2
    assert "panda::panda_actuation" in readable and "panda::panda_state" in readable
    assert "contact_results" not in readable


def test_hide_unused_ports_leaves_fully_connected_nodes_alone():
    dot = ('digraph g {\ns1 [shape=none, border=0, label=<\n<TABLE BORDER="0" CELLSPACING="0">\n'
           '<TR><TD BORDER="1" COLSPAN="2">\n<B>Gain</B>\n</TD></TR>\n<TR>\n'
           '<TD PORT="u0" BORDER="1" >u0</TD>\n<TD PORT="y0" BORDER="1" >y0</TD>\n</TR>\n</TABLE>\n>];\n'
           's1:y0:e -> s1:u0:w\n}')
    assert hide_unused_ports(dot) == dot
    lonely = dot.replace("s1:y0:e -> s1:u0:w", "")
    hidden = hide_unused_ports(lonely)
    assert port_labels(hidden) == [] and "2 unused ports hidden" in hidden


def test_diagram_picture_writes_svg_or_dot(panda_diagram, tmp_path):
    picture = diagram_picture(panda_diagram, tmp_path / "diagram")
    if shutil.which("dot"):
        text = picture.read_text()
        assert picture.suffix == ".svg" and text.lstrip().startswith(("<?xml", "<svg", "<!--"))
        assert "panda::panda_actuation" in text and "contact_results" not in text
    else:
        assert picture.suffix == ".dot" and picture.read_text() == diagram_graphviz(panda_diagram)
