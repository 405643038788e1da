"""Meshcat recordings as self-contained HTML, framed on the task, and readable pictures of diagrams."""

from __future__ import annotations

import math
import re
import shutil
from pathlib import Path

import numpy as np
from pydrake.geometry import Meshcat, Rgba

from ..data import atomic_write

# Meshcat's default perspective camera: three.js's vertical field of view (degrees).
MESHCAT_FOV_DEG = 75.0
# From the target towards the camera: in front of the robot (+x, where the table is), to its
# right (-y, so a letter drawn in the table's x-y plane reads roughly upright) and above.
DEFAULT_VIEW_DIRECTION = (0.6, -1.0, 0.9)


def draw_trace(meshcat: Meshcat, name: str, points, rgba=(0.1, 0.2, 0.8, 1.0), width: float = 3.0):
    """A polyline through points (N, 3), e.g. the pen tip's path."""
    points = np.asarray(points, float)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"draw_trace: points must be (N, 3), got {points.shape}")
    meshcat.SetLine(f"/traces/{name}", points.T, width, Rgba(*rgba))


def camera_pose_for(points, *, margin: float = 1.2, direction=DEFAULT_VIEW_DIRECTION,
                    min_radius: float = 0.05, fov_deg: float = MESHCAT_FOV_DEG):
    """(camera_in_world, target_in_world): look at the bounding-box centre of points (N, 3) along
    `direction` from a distance at which the box's bounding sphere, enlarged by `margin`, fits the
    vertical field of view."""
    points = np.asarray(points, float).reshape(-1, 3)
    points = points[np.all(np.isfinite(points), axis=1)]
    if len(points) == 0:
        raise ValueError("frame_camera: no finite points to frame")
    lo, hi = points.min(0), points.max(0)
    target = 0.5 * (lo + hi)
    # A single point or a tiny trace still gets a sensible, non-degenerate distance.
    radius = max(0.5 * float(np.linalg.norm(hi - lo)), min_radius)
    distance = margin * radius / math.sin(math.radians(fov_deg) / 2)
    direction = np.asarray(direction, float)
    return target + distance * direction / np.linalg.norm(direction), target


def frame_camera(meshcat: Meshcat, points, *, margin: float = 1.2, direction=DEFAULT_VIEW_DIRECTION,
                 min_radius: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Point Meshcat's camera at what matters, points (N, 3) such as pen-tip traces or demos,
    obliquely from the front and above (see `camera_pose_for`); returns (camera, target) in world."""
    camera, target = camera_pose_for(points, margin=margin, direction=direction, min_radius=min_radius)
    # SetCameraPose ends up in StaticHtml as set_property(.../rotated/<object>, position) + set_target.
    meshcat.SetCameraPose(camera, target)
    return camera, target


def export_html(meshcat: Meshcat, path, frame=None) -> Path:
    """Write the current scene (with any published recording) as one self-contained HTML file;
    with `frame` (points (N, 3)) the camera opens framed on those points (`frame_camera`)."""
    if frame is not None:
        frame_camera(meshcat, frame)
    html = meshcat.StaticHtml().encode()
    path = Path(path)
    atomic_write(path, lambda f: f.write(html))
    return path


# A leaf system's node in Drake's Graphviz text: an HTML table with one cell per port.
_NODE = re.compile(r'^(?P<id>\w+) \[shape=none, border=0, label=<\n(?P<table><TABLE[^>]*>)\n'
                   r'(?P<rows>.*?)\n</TABLE>\n>\];$', re.M | re.S)
_CELL = re.compile(r'<TD(?P<attrs>[^>]*)>(?P<body>.*?)</TD>', re.S)
_PORT = re.compile(r'PORT="(?P<port>[uy]\d+)"')
_EDGE_END = re.compile(r'(\w+):([uy]\d+)')
_ROWSPAN = re.compile(r'\s*ROWSPAN="\d+"')


def _with_rowspan(cell: str, span: int) -> str:
    cell = _ROWSPAN.sub("", cell, count=1)
    return cell if span <= 1 else cell.replace("<TD", f'<TD ROWSPAN="{span}"', 1)


def _column(cells: list[str], rows: int, filler: str) -> list[str]:
    # Drake's layout: the shorter column's last cell spans the remaining rows.
    if not cells:
        return [_with_rowspan(filler, rows)]
    return cells[:-1] + [_with_rowspan(cells[-1], rows - len(cells) + 1)]


def hide_unused_ports(dot: str) -> str:
    """Drake Graphviz text with every leaf system's ports that no edge uses removed from its node
    (a grey line says how many were hidden)."""
    used = {m.groups() for line in dot.splitlines() if "->" in line for m in _EDGE_END.finditer(line)}

    def rebuild(node: re.Match) -> str:
        cells = [(c.group(0), c.group("attrs"), c.group("body")) for c in _CELL.finditer(node["rows"])]
        if not cells or 'COLSPAN="2"' not in cells[0][1]:
            return node.group(0)  # not the table layout this rewrite knows: leave it as Drake drew it
        header, inputs, outputs, marker, hidden = cells[0][0], [], [], None, 0
        for cell, attrs, body in cells[1:]:
            port = _PORT.search(attrs)
            if 'STYLE="dotted"' in attrs:
                marker = cell  # the "(split)" cell of a system drawn as separate input/output nodes
            elif port and body.strip():
                if (node["id"], port["port"]) in used:
                    (inputs if port["port"][0] == "u" else outputs).append(cell)
                else:
                    hidden += 1
        if hidden == 0:
            return node.group(0)
        n = max(len(inputs), len(outputs), 1)
        # A split system's input node keeps its "(split)" cell on the right, its output node on the left.
        marker_left = marker is not None and _PORT.search(node["rows"])["port"][0] == "y"
        left = _column(inputs, n, marker if marker_left else '<TD BORDER="1" COLOR="grey" SIDES="BL"></TD>')
        right = _column(outputs, n, marker if marker is not None and not marker_left else
                        '<TD BORDER="1" COLOR="grey" SIDES="BR"></TD>')
        rows = [f"<TR>{header}</TR>"]
        for i in range(n):
            rows.append("<TR>\n" + "\n".join(c[i] for c in (left, right) if i < len(c)) + "\n</TR>")
        rows.append(f'<TR><TD COLSPAN="2" BORDER="0"><FONT COLOR="grey" POINT-SIZE="10">'
                    f'{hidden} unused port{"s" if hidden > 1 else ""} hidden</FONT></TD></TR>')
        return (f'{node["id"]} [shape=none, border=0, label=<\n{node["table"]}\n'
                + "\n".join(rows) + "\n</TABLE>\n>];")

    return _NODE.sub(rebuild, dot)


def _plant_split_options(diagram, max_depth: int, prefix: str = "") -> dict[str, str]:
    """{"<path>/split": "I/O"} for every MultibodyPlant drawn within max_depth."""
    options = {}
    if max_depth <= 0 or not hasattr(diagram, "GetSystems"):
        return options
    for system in diagram.GetSystems():
        path = prefix + system.get_name()
        if "MultibodyPlant<" in system.GetSystemType():
            options[path + "/split"] = "I/O"
        else:
            options.update(_plant_split_options(system, max_depth - 1, path + "/"))
    return options


def diagram_graphviz(diagram, max_depth: int = 2, hide_unused: bool = True) -> str:
    """The Graphviz text `diagram_picture` draws: Drake's, with each MultibodyPlant split into an
    input and an output node (Drake's "split": "I/O" option, which unrolls the plant/SceneGraph
    cycle) and, with hide_unused, the ports no edge uses dropped (`hide_unused_ports`)."""
    options = _plant_split_options(diagram, max_depth)
    try:
        dot = diagram.GetGraphvizString(max_depth=max_depth, options=options)
    except TypeError:  # pydrake older than 1.13 has no options argument
        dot = diagram.GetGraphvizString(max_depth=max_depth)
    return hide_unused_ports(dot) if hide_unused else dot


def diagram_picture(diagram, path_stem) -> Path:
    """SVG of the diagram where Graphviz's `dot` exists, the `.dot` text otherwise."""
    dot = diagram_graphviz(diagram)
    stem = Path(path_stem)
    if shutil.which("dot"):
        import pydot
        (graph,) = pydot.graph_from_dot_data(dot)
        svg = graph.create_svg()
        out = stem.with_suffix(".svg")
        atomic_write(out, lambda f: f.write(svg))
        return out
    out = stem.with_suffix(".dot")
    atomic_write(out, lambda f: f.write(dot.encode()))
    return out
