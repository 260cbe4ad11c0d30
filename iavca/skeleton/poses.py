"""The named poses and motions shipped in ``skeletons/poses`` (standing, walking, running,
sitting, squatting, deep_squat, cross_legged, arm_raise, reaching_overhead, arms_crossed): one
``.mot`` each, authored from ``skeletons/poses.toml`` (``skeletons/author_poses.py``)."""

from __future__ import annotations

from pathlib import Path

from ..data import package_files, package_toml
from ..errors import pick


def named_poses() -> dict[str, Path]:
    """Name -> path of the named poses and motions shipped in ``skeletons/poses``, in the
    order ``poses.toml`` gives them."""
    files = package_files("iavca.skeletons", "poses", ".mot")
    order = list(package_toml("iavca.skeletons", "poses.toml"))
    return {n: files[n] for n in sorted(files, key=lambda n: (order.index(n) if n in order else len(order), n))}


def named_pose(name: str) -> Path:
    """The shipped ``.mot`` of one named pose; :class:`UnknownNameError` listing the others."""
    return pick("pose", name, named_poses())
