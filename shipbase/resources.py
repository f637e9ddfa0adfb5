"""The files shiphil ships (scenarios, campaigns, vessels, the CAN DBC), found
through :mod:`importlib.resources`.

They live in the repository's top-level ``configs/`` folder, which
pyproject.toml installs as the package ``shipbase.configs`` (a package-dir
mapping, the files as package data). So one lookup serves a wheel (the files
under site-packages/shipbase/configs/), an editable install (setuptools'
finder maps the package to the repository's configs/) and a plain checkout
on ``sys.path`` without any install (the folder beside shipbase/).

Wheels install unpacked, so the files are real files: they are handed to
the autopilot and emulator processes by path, hence :class:`~pathlib.Path`
everywhere here.

A scenario or campaign is named by a file path, or by its name alone
(``paper_line``), which means the shipped one; ``configs/...`` as the
repository spells it also finds the shipped file from any directory.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from shipbase.errors import ConfigError

__all__ = ["config_root", "config_file", "scenario_path", "campaign_path", "shipped", "DEFAULT_DBC"]

PACKAGE = "shipbase.configs"


def config_root() -> Path:
    """The folder of the shipped configs (the installed ``shipbase.configs``)."""
    try:
        root = resources.files(PACKAGE)
    except ModuleNotFoundError:  # a checkout on sys.path, not installed
        root = Path(__file__).resolve().parent.parent / "configs"
        if not root.is_dir():
            raise
    if not isinstance(root, Path):  # e.g. a zip import: nothing to hand a child process
        raise RuntimeError(f"{PACKAGE} is not installed as files on disk ({root!r})")
    return root


def config_file(relpath: str) -> Path:
    """A shipped file by its path inside configs/, e.g. ``"can/shiphil.dbc"``."""
    return config_root().joinpath(*Path(relpath).parts)


def shipped(kind: str) -> list[str]:
    """The names of the shipped files of one kind ("scenarios", "campaigns")."""
    folder = config_root() / kind
    return sorted(p.stem for p in folder.glob("*.toml")) if folder.is_dir() else []


def _find(arg: str | Path, kind: str) -> Path:
    p = Path(arg)
    if p.exists() or p.is_absolute():  # the user's own file (or a missing absolute path)
        return p
    if len(p.parts) == 1:  # a bare name: the shipped file of that name
        name = p.name if p.suffix == ".toml" else p.name + ".toml"
        hit = config_root() / kind / name
        if hit.is_file():
            return hit
        raise ConfigError(f"{arg}: file not found, nor a shipped {kind[:-1]} (shipped: "
                          f"{', '.join(shipped(kind)) or 'none'})")
    if p.parts[0] == "configs":  # the repository's spelling, from another directory
        hit = config_root().joinpath(*p.parts[1:])
        if hit.is_file():
            return hit
    return p  # not found: the loader says so, naming what the user wrote


def scenario_path(arg: str | Path) -> Path:
    """A scenario file: ``arg`` itself when it exists, else the shipped
    scenario of that name (``paper_line`` or ``paper_line.toml``)."""
    return _find(arg, "scenarios")


def campaign_path(arg: str | Path) -> Path:
    """A campaign file: ``arg`` itself when it exists, else the shipped one
    of that name (``demo``, ``robustness``)."""
    return _find(arg, "campaigns")


DEFAULT_DBC = config_file("can/shiphil.dbc")
