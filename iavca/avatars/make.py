"""``iavca.avatars.make``: an individual avatar from a preset or body parameters, cached.

The first call for a body builds its skin (:func:`.bodies.make_surface`), repairs it, finds its
joint centres and individualizes the shipped standard anatomy (:mod:`.individual`); the
result is written to the user cache directory (``platformdirs``; ``IAVCA_CACHE_DIR``
overrides it) under a key of the body parameters, the resolution, the standard anatomy's
content hash and the iavca version, and later calls read it back.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import json
import logging
import os
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

from threadpoolctl import threadpool_limits

from ..io import read_model, write_model
from ..mesh.model import FEModel
from .bodies import BodySpec, joint_centres, make_surface
from .bodies import preset as named_preset
from .individual import individualize
from .makehuman import MakeHumanAssets
from .store import load
from .surface import repair

log = logging.getLogger(__name__)

#: Bump when the individualization method changes results (invalidates cached avatars);
#: docs/design-notes/avatars.md says what each version changed.
METHOD_VERSION = 11


def cache_dir() -> Path:
    """Where made avatars are kept: ``$IAVCA_CACHE_DIR`` or the user cache directory."""
    if os.environ.get("IAVCA_CACHE_DIR"):
        return Path(os.environ["IAVCA_CACHE_DIR"])
    import platformdirs

    return Path(platformdirs.user_cache_dir("iavca")) / "avatars"


def cache_key(spec: BodySpec, resolution: str, standard_version: str) -> str:
    text = json.dumps(
        {
            "spec": asdict(spec),
            "resolution": resolution,
            "standard": standard_version,
            "method": METHOD_VERSION,
            "iavca": importlib.metadata.version("iavca"),
        },
        sort_keys=True,
    )
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def make(
    preset: str | None = None,
    *,
    spec: BodySpec | None = None,
    resolution: str = "standard",
    cache: bool = True,
    progress: Callable[[str], None] | None = None,
) -> FEModel:
    """The avatar of ``preset`` (a name of :func:`.bodies.presets`) or of ``spec``.

    With neither, the standard anatomy itself (MakeHuman's base body). The model carries the
    tissue label table (``label_names``) and the rest-pose joint centres as node sets
    ``joint_centre:<name>`` (one node each, at the centre). ``progress(stage)`` is told each
    stage as it starts (a progress display).
    """
    std = load(resolution)
    if preset is None and spec is None:
        return std.model()
    if preset is not None and spec is not None:
        raise TypeError("give a preset or a spec, not both")
    spec = named_preset(preset) if preset is not None else spec
    name = preset or "body"
    path = cache_dir() / f"{name}_{resolution}_{cache_key(spec, resolution, std.version)}.npz"
    if cache and path.is_file():
        log.info("avatar %s (%s) from the cache: %s", name, resolution, path)
        return read_model(path)
    model, _ = make_individual(spec, resolution, title=f"iavca avatar {name} ({resolution})", progress=progress)
    if cache:
        write_model(model, path, overwrite=True)  # atomic: a temporary file renamed
        log.info("avatar %s (%s) cached in %s", name, resolution, path)
    return model


def make_individual(
    spec: BodySpec,
    resolution: str = "standard",
    *,
    title: str = "",
    assets: MakeHumanAssets | None = None,
    progress: Callable[[str], None] | None = None,
):
    """(model, :class:`.individual.IndividualReport`) for ``spec``, never cached.

    The linear algebra runs on one BLAS thread (threadpoolctl), so a body comes out the same to
    the last digit whatever number of threads the process allows: with two threads the
    standard male_average's positions differed by 3e-10 mm from one thread's, enough to change
    the quality gate's path in a deep squat, and the avatar cache keeps whichever was made
    first."""
    tell = progress or (lambda stage: None)
    assets = assets or MakeHumanAssets()
    with threadpool_limits(limits=1, user_api="blas"):
        tell("body surface (MakeHuman targets)")
        surface = make_surface(spec, assets)
        tell("skin repair")
        skin, moved = repair(surface.vertices_mm, surface.triangles)
        log.info("%s: skin repaired (%d vertices moved)", title or "body", moved)
        tell(f"individualization of the {resolution} anatomy")
        return individualize(load(resolution), skin, surface.triangles, joint_centres(surface, assets), title=title)
