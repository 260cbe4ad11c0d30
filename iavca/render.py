"""Headless PNG renders of models (pyvista/VTK offscreen; EGL on Mesa works without a screen).

pyvista is imported only when a picture is asked for; without it the call raises
:class:`~iavca.errors.OptionalDependencyError` with the install hint.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import OptionalDependencyError
from .io.atomic import atomic_outputs
from .mesh.model import FEModel


def kind_colours(items, bone_palette: Sequence[str], other_palette: Sequence[str]) -> dict:
    """Key -> colour for ``items`` of (key, kind, fixed colour or None): a fixed colour where
    given, else the next colour of ``bone_palette`` for kind "bone" and of ``other_palette``
    for the rest, each palette cycled in its own order."""
    out, used = {}, {"bone": 0, "other": 0}
    for key, kind, fixed in items:
        if fixed:
            out[key] = fixed
            continue
        group = "bone" if kind == "bone" else "other"
        palette = bone_palette if group == "bone" else other_palette
        out[key] = palette[used[group] % len(palette)]
        used[group] += 1
    return out


def _pyvista():
    try:
        import pyvista
    except ImportError:  # pragma: no cover - depends on the environment
        raise OptionalDependencyError("pyvista", "rendering PNG pictures") from None
    pyvista.OFF_SCREEN = True
    from vtkmodules.vtkCommonCore import vtkLogger

    vtkLogger.SetStderrVerbosity(vtkLogger.VERBOSITY_ERROR)  # no "bad X server connection" warning off screen
    return pyvista


def _legend(pv, plotter, entries: list[list]) -> None:
    """A legend in the lower left: a square of each entry's colour and its name in black
    (VTK colours an entry's text like its symbol, which leaves light colours unreadable on
    white; the squares are icons instead, the text colour black)."""
    legend = plotter.add_legend(
        entries, bcolor="white", border=False, size=(0.42, min(0.9, 0.028 * len(entries))), loc="lower left", face=None
    )
    for i, (_, colour) in enumerate(entries):
        icon = pv.ImageData(dimensions=(8, 8, 1))
        icon.point_data["rgb"] = np.tile(np.asarray(pv.Color(colour).int_rgb, np.uint8), (64, 1))
        legend.SetEntryIcon(i, icon)  # the colour square (its active scalars, set above)
        legend.SetEntryColor(i, 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Panel:
    """One picture in a grid: a model (optionally at other node positions), coloured per
    element by ``groups`` (M,) int with ``colors`` group -> colour name or RGB."""

    title: str
    model: FEModel
    groups: np.ndarray
    colors: Mapping[int, object]
    nodes_mm: np.ndarray | None = None
    clip_normal: Sequence[float] | None = None  # keep the half on the negative side of this plane through the centre
    clip_origin_mm: Sequence[float] | None = None
    hidden: tuple[int, ...] = field(default=())  # groups left out (e.g. skin, for a cut-away)
    view_vector: Sequence[float] | None = None  # where the camera is, seen from the model (y stays up); else `view`
    edges: bool = True  # draw element edges
    zoom: float = 1.0  # camera zoom after fitting the view to the model
    #: a heat map instead of the group colours: (M,) values per element, their name and range
    #: (a colour bar under the panel); ``ghost``: the groups drawn faintly around the heat map
    scalars: np.ndarray | None = None
    scalar_name: str = ""
    clim: tuple[float, float] | None = None
    cmap: str = "inferno"
    ghost: tuple[int, ...] = field(default=())
    #: group -> name: a legend of the colours shown
    legend: Mapping[int, str] | None = None


def _plotter(pv, n_panels: int, columns: int, panel_size: tuple[int, int]):
    """An offscreen plotter with a white grid of ``n_panels`` subplots."""
    rows = -(-n_panels // columns)
    plotter = pv.Plotter(
        off_screen=True,
        shape=(rows, columns),
        window_size=(panel_size[0] * columns, panel_size[1] * rows),
        border=False,
    )
    plotter.set_background("white")
    return plotter


def _save(plotter, path: str | Path, overwrite: bool) -> Path:
    """Write the plotter's picture to the PNG ``path`` atomically and close it."""
    path = Path(path)
    with atomic_outputs(path, overwrite=overwrite) as out:
        plotter.screenshot(str(out.path))
    plotter.close()
    return path


def _grid(pv, panel: Panel):
    model = panel.model
    xyz = model.nodes_mm if panel.nodes_mm is None else np.asarray(panel.nodes_mm)
    cells = np.hstack([np.full((model.n_elements, 1), 4), model.tets]).ravel()
    grid = pv.UnstructuredGrid(cells, np.full(model.n_elements, pv.CellType.TETRA, np.uint8), xyz)
    grid.cell_data["group"] = np.asarray(panel.groups)
    if panel.scalars is not None:
        grid.cell_data["value"] = np.asarray(panel.scalars, float)
    if panel.hidden:
        grid = grid.extract_cells(np.flatnonzero(~np.isin(panel.groups, panel.hidden)))
    if panel.clip_normal is not None:
        origin = panel.clip_origin_mm if panel.clip_origin_mm is not None else xyz.mean(axis=0)
        grid = grid.clip(normal=tuple(panel.clip_normal), origin=tuple(origin), crinkle=True)
    return grid


def _heat_map(pv, plotter, panel: Panel, grid) -> None:
    """The panel's scalars on its elements (those not ghosted), the ghosted groups faint grey,
    a horizontal colour bar named ``scalar_name``."""
    ghost = np.isin(grid.cell_data["group"], panel.ghost)
    if ghost.any():
        plotter.add_mesh(grid.extract_cells(np.flatnonzero(ghost)), color="#bbbbbb", opacity=0.12)
    shown = grid.extract_cells(np.flatnonzero(~ghost))
    if shown.n_cells:
        bar = {
            "title": panel.scalar_name,
            "vertical": False,
            "position_x": 0.15,
            "position_y": 0.04,
            "width": 0.7,
            "color": "black",
            "fmt": "%.2f",
        }
        plotter.add_mesh(
            shown, scalars="value", cmap=panel.cmap, clim=panel.clim, show_edges=False, scalar_bar_args=bar
        )


def render_panels(
    panels: Sequence[Panel],
    path: str | Path,
    *,
    columns: int = 2,
    panel_size: tuple[int, int] = (640, 480),
    view: str = "xy",
    overwrite: bool = False,
    link_views: bool = True,
) -> Path:
    """Render ``panels`` in a grid into the PNG ``path`` (written atomically)."""
    pv = _pyvista()
    plotter = _plotter(pv, len(panels), columns, panel_size)
    for k, panel in enumerate(panels):
        plotter.subplot(k // columns, k % columns)
        grid = _grid(pv, panel)
        if not grid.n_cells or "group" not in grid.cell_data:  # everything hidden or clipped away
            plotter.add_text(f"{panel.title}: nothing to show", font_size=11, color="black")
            continue
        if panel.scalars is not None:
            _heat_map(pv, plotter, panel, grid)
        else:
            for group, colour in panel.colors.items():
                part = grid.extract_cells(np.flatnonzero(grid.cell_data["group"] == group))
                if part.n_cells:
                    plotter.add_mesh(part, color=colour, show_edges=panel.edges, edge_color="#303030", line_width=0.5)
        if panel.legend:
            shown = set(np.unique(grid.cell_data["group"]).tolist())
            entries = [[name, panel.colors[g]] for g, name in panel.legend.items() if g in shown and g in panel.colors]
            if entries:
                _legend(pv, plotter, entries)
        plotter.add_text(panel.title, font_size=11, color="black")
        if panel.view_vector is not None:
            plotter.view_vector(tuple(float(c) for c in panel.view_vector), viewup=(0.0, 1.0, 0.0))
        else:
            getattr(plotter, f"view_{view}")()
        plotter.reset_camera()
        if panel.zoom != 1.0:
            plotter.camera.zoom(panel.zoom)
    if link_views:
        plotter.link_views()
    return _save(plotter, path, overwrite)


@dataclass(frozen=True)
class SkeletonPanel:
    """Joint centres (J, 3) and bones as pairs of joint indices, for a stick-figure picture."""

    title: str
    centres_mm: np.ndarray
    bones: tuple[tuple[int, int], ...]


def render_skeletons(
    panels: Sequence[SkeletonPanel],
    path: str | Path,
    *,
    columns: int = 5,
    panel_size: tuple[int, int] = (360, 520),
    overwrite: bool = False,
) -> Path:
    """Stick figures (bones as tubes, joint centres as spheres), one panel each, side view."""
    pv = _pyvista()
    plotter = _plotter(pv, len(panels), columns, panel_size)
    for k, panel in enumerate(panels):
        plotter.subplot(k // columns, k % columns)
        pts = np.asarray(panel.centres_mm, float)
        lines = np.hstack([[2, a, b] for a, b in panel.bones]) if panel.bones else np.zeros(0, int)
        poly = pv.PolyData(pts, lines=lines)
        plotter.add_mesh(poly.tube(radius=8.0), color="#8c6d46")
        plotter.add_mesh(
            pv.PolyData(pts).glyph(geom=pv.Sphere(radius=14.0), scale=False, orient=False), color="#b2182b"
        )
        plotter.add_text(panel.title, font_size=11, color="black")
        plotter.view_vector((1.0, 0.0, 0.0), viewup=(0.0, 1.0, 0.0))  # from the left side: sagittal plane, y up
        plotter.reset_camera()
    return _save(plotter, path, overwrite)
