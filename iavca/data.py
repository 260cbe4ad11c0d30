"""Package data: TOML files shipped inside iavca (``iavca.skeletons``, ``iavca.avatars``)."""

from __future__ import annotations

import tomllib
from importlib import resources
from pathlib import Path


def package_path(package: str, name: str) -> Path:
    """The file ``name`` of the installed package ``package``."""
    return Path(str(resources.files(package) / name))


def package_toml(package: str, name: str) -> dict:
    """The TOML file ``name`` of the installed package ``package``, parsed."""
    with open(package_path(package, name), "rb") as fh:
        return tomllib.load(fh)


def package_files(package: str, folder: str, suffix: str) -> dict[str, Path]:
    """Stem -> path of the files ending in ``suffix`` in ``folder`` of ``package``."""
    root = resources.files(package) / folder
    return {p.name[: -len(suffix)]: Path(str(p)) for p in root.iterdir() if p.name.endswith(suffix)}


def read_toml_file(path: str | Path, what: str) -> dict:
    """A user's TOML file (a plan, a label map), parsed; a clear error naming it otherwise."""
    from .errors import InputError

    path = Path(path)
    try:
        return tomllib.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"cannot read the {what} ({exc})", path=path) from None
