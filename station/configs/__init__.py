"""The shipped bench configs, installed with the station as package data (a wheel included).

A `--config` argument names a file; where no such file exists and the argument is a shipped
config's name (`sim-he2011`, `sim-he2011.toml` or the checkout-era `configs/sim-he2011.toml`),
it is the shipped file (`resolve_config_path`). Relative paths inside a shipped config (the
simulator's `distortion_map`) resolve against this folder, as for any config file.
"""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

from station.errors import ConfigError

CONFIGS_DIR = Path(str(files(__name__)))  # the installed folder of the shipped configs
LEGACY_FOLDER = "configs"  # where the checkout kept them before they became package data


def shipped_names() -> list[str]:
    """Names of the shipped configs, without `.toml`, sorted."""
    return sorted(path.stem for path in CONFIGS_DIR.glob("*.toml"))


def _shipped_stem(path: Path) -> str | None:
    """The shipped config's name that `path` spells, or None."""
    if path.parent not in (Path("."), Path(LEGACY_FOLDER)):
        return None
    stem = path.name.removesuffix(".toml")
    return stem if (CONFIGS_DIR / f"{stem}.toml").is_file() else None


def shipped_config(name: str) -> Path:
    """The installed file of the shipped config `name` (with or without `.toml`)."""
    stem = _shipped_stem(Path(name))
    if stem is None:
        raise ConfigError(
            [f"<file>: {name} is not a shipped config; shipped: {', '.join(shipped_names())}"],
            str(name),
        )
    return CONFIGS_DIR / f"{stem}.toml"


def resolve_config_path(path: str | Path) -> Path:
    """`path` if it exists; else the shipped config it names, if any; else `path` unchanged
    (the caller then reports the missing file)."""
    path = Path(path)
    if path.exists():
        return path
    stem = _shipped_stem(path)
    return path if stem is None else CONFIGS_DIR / f"{stem}.toml"
