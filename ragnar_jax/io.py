"""The only bridge to files: robot parameter files (TOML).

A parameter file overrides any subset of the defaults of MODEL.md:

    schema = "ragnar-params/1"
    [geometry]
    distal_length = 0.61
    [inertia]
    effector_mass = 0.25

Unknown sections or keys, wrong shapes, non-finite values and non-positive lengths or masses
are errors that name the key and say what was expected.
"""

from __future__ import annotations

import hashlib
import tomllib
from pathlib import Path

import numpy as np
import tomli_w

from .params import default_params, validate_params
from .types import SECTIONS, SHAPES, RobotParams

PARAMS_SCHEMA = "ragnar-params/1"


def params_to_dict(params: RobotParams) -> dict:
    """Plain nested dict of lists/floats, the TOML layout."""
    params = validate_params(params)
    out: dict = {"schema": PARAMS_SCHEMA}
    for name in SECTIONS:
        section = getattr(params, name)
        out[name] = {key: np.asarray(getattr(section, key)).tolist() for key in SHAPES[name]}
    return out


def params_from_dict(data: dict, *, source: str = "parameters") -> RobotParams:
    """Defaults overridden by `data` (the TOML layout), validated."""
    if not isinstance(data, dict):
        raise ValueError(f"{source}: expected a table of sections, got {type(data).__name__}")
    data = dict(data)
    schema = data.pop("schema", PARAMS_SCHEMA)
    if schema != PARAMS_SCHEMA:
        raise ValueError(f"{source}: schema must be {PARAMS_SCHEMA!r}, got {schema!r}")
    unknown = set(data) - set(SECTIONS)
    if unknown:
        raise ValueError(f"{source}: unknown section(s) {sorted(unknown)}; "
                         f"expected some of {sorted(SECTIONS)}")
    base = default_params()
    sections = {}
    for name, cls in SECTIONS.items():
        table = data.get(name, {})
        if not isinstance(table, dict):
            raise ValueError(f"{source}: [{name}] must be a table, got {table!r}")
        unknown = set(table) - set(SHAPES[name])
        if unknown:
            raise ValueError(f"{source}: unknown key(s) {sorted(unknown)} in [{name}]; "
                             f"expected some of {sorted(SHAPES[name])}")
        current = getattr(base, name)._asdict()
        current.update(table)
        sections[name] = cls(**current)
    try:
        return validate_params(RobotParams(**sections))
    except ValueError as err:
        raise ValueError(f"{source}: {err}") from None


def _read_toml(path) -> dict:
    path = Path(path)
    try:
        text = path.read_bytes()
    except OSError as err:
        raise ValueError(f"cannot read {path}: {err.strerror}") from None
    try:
        return tomllib.loads(text.decode("utf-8"))
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as err:
        raise ValueError(f"{path}: not a valid TOML file ({err})") from None


def load_params(path) -> RobotParams:
    """Read a parameter file; keys it does not set keep their defaults."""
    return params_from_dict(_read_toml(path), source=str(path))


def save_params(params: RobotParams, path) -> None:
    """Write every parameter to a TOML file that `load_params` reads back exactly."""
    Path(path).write_text(tomli_w.dumps(params_to_dict(params)))


def params_digest(params: RobotParams) -> str:
    """sha256 of the canonical TOML form of the parameters (for provenance and checks)."""
    return hashlib.sha256(tomli_w.dumps(params_to_dict(params)).encode()).hexdigest()
