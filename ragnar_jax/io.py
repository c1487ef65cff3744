"""The only bridge to files: robot parameter files, gains files and `read_toml` for
other TOML inputs (the tuning spec of `design.spec`).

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
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import tomli_w

from .controller import Gains
from .params import check_leaf, default_params, validate_params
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


def read_toml(path) -> dict:
    """A TOML file as a dict; ValueError naming the file if it cannot be read or parsed."""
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
    return params_from_dict(read_toml(path), source=str(path))


def save_params(params: RobotParams, path) -> None:
    """Write every parameter to a TOML file that `load_params` reads back exactly."""
    Path(path).write_text(tomli_w.dumps(params_to_dict(params)))


def params_digest(params: RobotParams) -> str:
    """sha256 of the canonical TOML form of the parameters (for provenance and checks)."""
    return hashlib.sha256(tomli_w.dumps(params_to_dict(params)).encode()).hexdigest()


# ---------------------------------------------------------------- gains files

GAINS_SCHEMA = "ragnar-gains/1"


@dataclass(frozen=True)
class GainsFile:
    """A designed set of gains with where it holds, where it came from and how it did.

    validity: delays_s (tuple of s) and the workspace box (lower, upper (4,)) it was verified on.
    provenance: params_sha256, tool_version, created (ISO 8601), command.
    metrics: held-out overshoot figures (fractions; 0.01 = 1 percentage point), see `tune`.
    """

    gains: Gains
    control_period_s: float
    delays_s: tuple
    workspace_lower: tuple
    workspace_upper: tuple
    params_sha256: str
    tool_version: str
    created: str
    command: str
    metrics: dict = field(default_factory=dict)


_METRIC_KEYS = {
    "target_overshoot": (4,),
    "worst_abs_error": (),
    "mean_abs_error": (),
    "spread": (),
    "divergences": (),
    "peak_torque_over_limit": (),
}


def _require(table: dict, key: str, where: str, source: str):
    if key not in table:
        raise ValueError(f"{source}: missing key {key!r} in {where}")
    return table[key]


def _check_keys(table: dict, allowed, where: str, source: str):
    unknown = sorted(set(table) - set(allowed))
    if unknown:
        raise ValueError(f"{source}: unknown key(s) {unknown} in {where}; expected {sorted(allowed)}")


def _string(value, key: str, source: str) -> str:
    if not isinstance(value, str):
        raise ValueError(f"{source}: {key} must be a string, got {value!r}")
    return value


def gains_file_to_dict(gf: GainsFile) -> dict:
    g = gf.gains
    return {
        "schema": GAINS_SCHEMA,
        "damping_law": g.damping_law,
        "kp": np.asarray(g.kp, dtype=np.float64).tolist(),
        "zeta": np.asarray(g.zeta, dtype=np.float64).tolist(),
        "control_period_s": float(gf.control_period_s),
        "validity": {"delays_s": [float(d) for d in gf.delays_s],
                     "workspace_lower": [float(v) for v in gf.workspace_lower],
                     "workspace_upper": [float(v) for v in gf.workspace_upper]},
        "provenance": {"params_sha256": gf.params_sha256, "tool_version": gf.tool_version,
                       "created": gf.created, "command": gf.command},
        "metrics": {k: (np.asarray(v).tolist() if k != "divergences" else int(v))
                    for k, v in gf.metrics.items()},
    }


def gains_file_from_dict(data: dict, *, source: str = "gains file") -> GainsFile:
    """Validate a parsed gains file; every error names the file, the field and what was
    expected."""
    try:
        return _parse_gains(data, source)
    except ValueError as err:
        msg = str(err)
        raise ValueError(msg if msg.startswith(source) else f"{source}: {msg}") from None


def _parse_gains(data: dict, source: str) -> GainsFile:
    if not isinstance(data, dict):
        raise ValueError(f"{source}: expected a TOML table, got {type(data).__name__}")
    schema = data.get("schema")
    if schema is None:
        raise ValueError(f"{source}: not a gains file (no schema key; expected "
                         f"schema = {GAINS_SCHEMA!r})")
    if schema != GAINS_SCHEMA:
        raise ValueError(f"{source}: schema must be {GAINS_SCHEMA!r}, got {schema!r}")
    top = ("schema", "damping_law", "kp", "zeta", "control_period_s", "validity", "provenance",
           "metrics")
    _check_keys(data, top, "the top level", source)
    law = _string(_require(data, "damping_law", "the top level", source), "damping_law", source)
    kp = check_leaf("kp", _require(data, "kp", "the top level", source), (4,), positive=True)
    zeta = check_leaf("zeta", _require(data, "zeta", "the top level", source), (4,),
                      positive=True)
    try:
        gains = Gains(kp, zeta, law)
    except ValueError as err:
        raise ValueError(f"{source}: {err}") from None
    period = float(check_leaf("control_period_s",
                              _require(data, "control_period_s", "the top level", source), (),
                              positive=True))
    validity = _require(data, "validity", "the top level", source)
    if not isinstance(validity, dict):
        raise ValueError(f"{source}: [validity] must be a table")
    _check_keys(validity, ("delays_s", "workspace_lower", "workspace_upper"), "[validity]", source)
    delays = _require(validity, "delays_s", "[validity]", source)
    if not isinstance(delays, list) or not delays:
        raise ValueError(f"{source}: validity.delays_s must be a non-empty list of seconds, "
                         f"got {delays!r}")
    delays = check_leaf("validity.delays_s", delays, (len(delays),), non_negative=True)
    lower = check_leaf("validity.workspace_lower",
                       _require(validity, "workspace_lower", "[validity]", source), (4,))
    upper = check_leaf("validity.workspace_upper",
                       _require(validity, "workspace_upper", "[validity]", source), (4,))
    if np.any(lower >= upper):
        raise ValueError(f"{source}: validity.workspace_lower must be below workspace_upper")
    prov = _require(data, "provenance", "the top level", source)
    if not isinstance(prov, dict):
        raise ValueError(f"{source}: [provenance] must be a table")
    _check_keys(prov, ("params_sha256", "tool_version", "created", "command"), "[provenance]",
                source)
    sha = _string(_require(prov, "params_sha256", "[provenance]", source), "params_sha256", source)
    if len(sha) != 64 or any(c not in "0123456789abcdef" for c in sha):
        raise ValueError(f"{source}: provenance.params_sha256 must be 64 hex digits, got {sha!r}")
    metrics_in = data.get("metrics", {})
    if not isinstance(metrics_in, dict):
        raise ValueError(f"{source}: [metrics] must be a table")
    _check_keys(metrics_in, _METRIC_KEYS, "[metrics]", source)
    metrics = {}
    for key, value in metrics_in.items():
        arr = check_leaf(f"metrics.{key}", value, _METRIC_KEYS[key], non_negative=True)
        metrics[key] = int(arr) if key == "divergences" else (arr if arr.ndim else float(arr))
    return GainsFile(
        gains=gains, control_period_s=period, delays_s=tuple(float(d) for d in delays),
        workspace_lower=tuple(lower.tolist()), workspace_upper=tuple(upper.tolist()),
        params_sha256=sha,
        tool_version=_string(_require(prov, "tool_version", "[provenance]", source),
                             "tool_version", source),
        created=_string(_require(prov, "created", "[provenance]", source), "created", source),
        command=_string(_require(prov, "command", "[provenance]", source), "command", source),
        metrics=metrics)


def load_gains(path) -> GainsFile:
    """Read and validate a gains file (schema ragnar-gains/1): ValueError naming the field."""
    return gains_file_from_dict(read_toml(path), source=str(path))


def save_gains(gf: GainsFile, path) -> None:
    """Write a gains file that `load_gains` reads back exactly."""
    data = gains_file_to_dict(gf)
    gains_file_from_dict(data, source="gains to save")  # never write a file we would reject
    Path(path).write_text(tomli_w.dumps(data))
