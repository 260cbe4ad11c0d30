"""Meshing resolutions of the standard anatomy (``resolutions.toml``): small and standard."""

from __future__ import annotations

from dataclasses import dataclass

from ..data import package_toml
from ..errors import InputError, pick
from . import tissues


@dataclass(frozen=True)
class Resolution:
    """Meshing parameters of one resolution (``resolutions.toml``)."""

    name: str
    edge_mm: float  # structure surface edges
    min_edge_mm: float  # on thin structures
    max_volume_mm3: float  # TetGen's volume bound
    radius_edge: float  # TetGen's radius-edge ratio bound (q)
    min_dihedral_deg: float  # TetGen's dihedral bound (q/)
    skin_vertices: int  # 0 = all MakeHuman skin vertices, else an evenly clustered skin
    min_layer_mm: float  # bone shells (ribs, cranium) at least this thick
    clearance_mm: float  # every structure at least this far inside the skin
    smoothing_sweeps: int  # per round
    improve_rounds: int  # rounds of swaps (if any) and smoothing
    swap_iterations: int  # Gmsh optimizer passes (edge and face swaps) after meshing; 0: none
    labels_only: tuple[str, ...] = ()  # tissues labelled after meshing at this resolution (too thin for its elements)
    region_min_radius_mm: float = 0.0  # a labelled region's tube radius / semi-axes at least this
    min_knee_space_mm: float = 0.0  # the tibial plateau at least this far below the femoral condyles
    needle_altitude_mm: float = 0.0  # elements below this altitude lose a short edge after meshing (0: none)
    needle_dihedral_deg: float = 0.0  # ... or below this dihedral angle

    def __post_init__(self) -> None:
        object.__setattr__(self, "labels_only", tuple(self.labels_only))


def resolutions(table: dict | None = None) -> dict[str, Resolution]:
    """Every resolution of ``resolutions.toml`` (or of ``table``, parsed the same way)."""
    table = package_toml("iavca.avatars", "resolutions.toml") if table is None else table
    known = set(tissues.label_ids())
    for name, values in table.items():
        unknown = sorted(set(values.get("labels_only", ())) - known)
        if unknown:
            raise InputError(
                "a resolution's labels_only names no tissue",
                path="iavca/avatars/resolutions.toml",
                field=f"{name}.labels_only",
                expected="tissue names of tissues.toml",
                actual=", ".join(unknown),
            )
    return {name: Resolution(name=name, **values) for name, values in table.items()}


def resolution(name: str) -> Resolution:
    return pick("resolution", name, resolutions())
