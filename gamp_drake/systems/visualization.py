"""Meshcat recordings as self-contained HTML, and pictures of diagrams."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
from pydrake.geometry import Meshcat, Rgba

from ..data import atomic_write


def draw_trace(meshcat: Meshcat, name: str, points, rgba=(0.1, 0.2, 0.8, 1.0), width: float = 3.0):
    """A polyline through points (N, 3), e.g. the pen tip's path."""
    meshcat.SetLine(f"/traces/{name}", np.asarray(points, float).T, width, Rgba(*rgba))


def export_html(meshcat: Meshcat, path) -> Path:
    """Write the current scene (with any published recording) as one self-contained HTML file."""
    html = meshcat.StaticHtml().encode()
    path = Path(path)
    atomic_write(path, lambda f: f.write(html))
    return path


def diagram_picture(diagram, path_stem) -> Path:
    """SVG of the diagram where Graphviz's `dot` exists, the `.dot` text otherwise."""
    dot = diagram.GetGraphvizString(max_depth=2)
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
