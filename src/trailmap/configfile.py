"""Reading YAML config files (safe_load) with one-line errors."""

from __future__ import annotations

from pathlib import Path

import yaml
from pydantic import ValidationError

from trailmap.errors import ConfigError


def load_yaml(path: str | Path) -> dict:
    """Read a YAML mapping with safe_load; a one-line ConfigError on any problem."""
    p = Path(path)
    try:
        data = yaml.safe_load(p.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{p}: config file not found") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" (line {mark.line + 1})" if mark else ""
        raise ConfigError(f"{p}: not valid YAML{where}; fix the syntax") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: expected a YAML mapping at the top level")
    return data


def validation_message(path: str | Path, exc: ValidationError) -> str:
    """One line naming the first invalid field of a config file."""
    err = exc.errors()[0]
    loc = ".".join(str(x) for x in err["loc"]) or "(top level)"
    return f"{path}: invalid value at {loc}: {err['msg']}"
