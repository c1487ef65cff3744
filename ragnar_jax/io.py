"""The only bridge to files: robot parameter files, gains files, plan files, excitation specs,
signal logs and `read_toml` for other TOML inputs (the tuning spec of `design.spec`).

A parameter file overrides any subset of the defaults of the built-in robot (docs/model.md):

    schema = "ragnar-params/1"
    [geometry]
    distal_length = 0.61
    [inertia]
    effector_mass = 0.25

Unknown sections or keys, wrong shapes, non-finite values and non-positive lengths or masses
are errors that name the key and say what was expected.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import os
import signal
import tempfile
import threading
import tomllib
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np
import tomli_w

from . import trajectory as tr
from .contact import Contact
from .controller import ControllerConfig, Gains
from .delay import DelayEstimate
from .excitation import ExcitationSpec
from .plan import Plan, check_plan
from .regions import Margins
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
    if "schema" not in data:
        raise ValueError(f"{source}: not a robot parameter file (no schema key; expected "
                         f"schema = {PARAMS_SCHEMA!r} on its first line)")
    schema = data.pop("schema")
    if schema != PARAMS_SCHEMA:
        raise ValueError(f"{source}: schema must be {PARAMS_SCHEMA!r}, got {schema!r}")
    if not isinstance(data.pop("provenance", {}), dict):  # where the numbers came from
        raise ValueError(f"{source}: [provenance] must be a table")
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


EXCITATION_SCHEMA = "ragnar-excite/1"


def load_excitation(path) -> ExcitationSpec:
    """An excitation spec file: `schema = "ragnar-excite/1"` and any fields of
    `ragnar_jax.excitation.ExcitationSpec` (the rest keep their defaults)."""
    data = read_toml(path)
    schema = data.pop("schema", None)
    if schema != EXCITATION_SCHEMA:
        raise ValueError(f"{path}: schema must be {EXCITATION_SCHEMA!r}, got {schema!r}")
    return ExcitationSpec.from_dict(data, source=str(path))


def load_params(path) -> RobotParams:
    """Read a parameter file; keys it does not set keep their defaults."""
    return params_from_dict(read_toml(path), source=str(path))


def save_params(params: RobotParams, path, provenance: dict | None = None) -> None:
    """Write every parameter to a TOML file that `load_params` reads back exactly, with an
    optional [provenance] table (`load_provenance`). Written to a temporary file and renamed,
    so a failure leaves no partial file."""
    data = params_to_dict(params)
    if provenance is not None:
        data["provenance"] = provenance
    write_atomic(path, tomli_w.dumps(data).encode())


def params_digest(params: RobotParams) -> str:
    """sha256 of the canonical TOML form of the parameters (for provenance and checks)."""
    return hashlib.sha256(tomli_w.dumps(params_to_dict(params)).encode()).hexdigest()


# ---------------------------------------------------------------- verified content

#: The provenance key that holds, per top-level key of a gains or plan file, the sha256 of the
#: content the tool verified; a key whose content no longer matches was edited by hand.
VERIFIED_KEY = "verified_sha256"


def verified_digests(data: dict) -> dict:
    """sha256 of each top-level key's canonical TOML (all but [provenance]) of a file's dict."""
    return {key: hashlib.sha256(tomli_w.dumps({key: value}).encode()).hexdigest()
            for key, value in data.items() if key != "provenance"}


def edited_keys(data: dict, source: str):
    """The top-level keys of a parsed gains or plan file whose content differs from what was
    verified (a sorted tuple, () if none), or None if the file states no digests (written by
    an older version). ValueError if the digests table is malformed."""
    prov = data.get("provenance")
    stated = prov.get(VERIFIED_KEY) if isinstance(prov, dict) else None
    if stated is None:
        return None
    if not isinstance(stated, dict) or not all(
            isinstance(v, str) and len(v) == 64 for v in stated.values()):
        raise ValueError(f"{source}: provenance.{VERIFIED_KEY} must be a table of sha256 "
                         f"digests (64 hex digits) per top-level key")
    own = verified_digests(data)
    return tuple(sorted(k for k in set(own) | set(stated) if own.get(k) != stated.get(k)))


def _with_digests(data: dict) -> dict:
    """`data` with provenance.verified_sha256 set from its own content."""
    data = dict(data)
    data["provenance"] = {**data["provenance"], VERIFIED_KEY: verified_digests(data)}
    return data


# ---------------------------------------------------------------- gains files

GAINS_SCHEMA = "ragnar-gains/2"
GAINS_SCHEMA_V1 = "ragnar-gains/1"  # still read: the `estimate` structure, no stated margins


@dataclass(frozen=True)
class GainsFile:
    """A designed set of gains with where it holds, where it came from and how it did.

    controller: the ControllerConfig the runner executes ([controller]: structure, velocity
        source and low-pass, FK iterations); compensated_delay_s: the delay it compensates;
        delay_estimate: None, or the runner compensates its estimate of the delay it
        measures, as stated (`ragnar_jax.delay.DelayEstimate`: [controller] compensated_delay =
        "measured"), clamped to validity.delays_s.
    validity: delays_s (tuple of s), the workspace box (lower, upper (4,)), the singularity
        margins (serial, parallel measures) and the test load per axis (N, N, N, N m; None if
        not stated) it was verified with.
    provenance: params_sha256, tool_version, created (ISO 8601), command, and the digests of
        the verified content (`VERIFIED_KEY`).
    metrics: held-out overshoot figures (fractions; 0.01 = 1 percentage point), see `tune`.
    edited: as read, the top-level keys whose content differs from what was verified (() when
        none; None for a file without digests).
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
    controller: ControllerConfig = ControllerConfig()
    compensated_delay_s: float = 0.0
    serial_margin: float = 0.0
    parallel_margin: float = 0.0
    test_load: tuple | None = None
    edited: tuple | None = ()  # keys edited since verification (`edited_keys`); None: no digests
    delay_estimate: DelayEstimate | None = None  # None: the fixed compensated_delay_s


# [metrics]: figures of the deployed chain (quantised), and of ideal sensors beside them
_METRIC_KEYS = {
    "target_overshoot": (4,),
    "worst_abs_error": (),
    "mean_abs_error": (),
    "spread": (),
    "divergences": (),
    "peak_torque_over_limit": (),
    "ideal_worst_abs_error": (),
    "ideal_divergences": (),
    "mismatch_worst_abs_error": (),
    "exact_delay_worst_abs_error": (),
    "smallest_load": (4,),
}
_COUNT_METRICS = ("divergences", "ideal_divergences")
_PROVENANCE_KEYS = ("params_sha256", "tool_version", "created", "command", VERIFIED_KEY)
_CONTROLLER_KEYS = ("structure", "compensated_delay_s", "velocity", "velocity_cutoff_hz",
                    "fk_iterations", "friction_compensation", "torque_rounding",
                    "compensated_delay", "delay_estimate_error_s", "unseen_delay_s",
                    "delay_window_cycles", "delay_slew_rate")
# [controller] compensated_delay = "measured" and the keys that state its estimate (all
# required with it, none without it): DelayEstimate's fields
_ESTIMATE_KEYS = {"delay_window_cycles": "window_cycles", "delay_slew_rate": "slew_rate",
                  "unseen_delay_s": "unseen_delay_s", "delay_estimate_error_s": "error_s"}
_VALIDITY_KEYS = ("delays_s", "workspace_lower", "workspace_upper", "serial_margin",
                  "parallel_margin", "test_load")


def _controller_to_dict(c: ControllerConfig, compensated_delay_s: float,
                        estimate: DelayEstimate | None = None) -> dict:
    out = {"structure": c.structure, "compensated_delay_s": float(compensated_delay_s),
           "velocity": c.velocity, "fk_iterations": int(c.fk_iterations),
           "friction_compensation": bool(c.friction_compensation),
           "torque_rounding": c.torque_rounding}
    if c.cutoff_hz is not None:  # absent: no low-pass
        out["velocity_cutoff_hz"] = float(c.cutoff_hz)
    if estimate is not None:  # absent: the runner compensates compensated_delay_s
        out["compensated_delay"] = "measured"
        for key, name in _ESTIMATE_KEYS.items():
            value = getattr(estimate, name)
            out[key] = int(value) if name == "window_cycles" else float(value)
    return out


def _estimate_from_dict(table: dict, source: str) -> DelayEstimate | None:
    """[controller]'s delay estimate: compensated_delay = "measured" with its keys, or
    "fixed" (or absent, an older file: the fixed compensated_delay_s) without them."""
    mode = _string(table.get("compensated_delay", "fixed"), "controller.compensated_delay",
                   source)
    given = sorted(k for k in _ESTIMATE_KEYS if k in table)
    if mode == "fixed":
        if given:
            raise ValueError(f"{source}: controller.{given[0]} states a delay estimate, but "
                             f"compensated_delay is not \"measured\" (the runner compensates the "
                             f"fixed compensated_delay_s); add compensated_delay = \"measured\" "
                             f"or remove {given}")
        return None
    if mode != "measured":
        raise ValueError(f"{source}: controller.compensated_delay must be \"measured\" (the "
                         f"runner's estimate of the delay it measures) or \"fixed\", got "
                         f"{mode!r}")
    kw = {}
    for key, name in _ESTIMATE_KEYS.items():
        value = _require(table, key, "[controller] (with compensated_delay = \"measured\")",
                         source)
        if name == "window_cycles":
            if isinstance(value, bool) or not isinstance(value, int):
                raise ValueError(f"{source}: controller.{key} must be an odd number of cycles, "
                                 f"got {value!r}")
            kw[name] = value
        else:
            kw[name] = float(check_leaf(f"controller.{key}", value, (), non_negative=True))
    try:
        return DelayEstimate(**kw).check()
    except ValueError as err:
        raise ValueError(f"{source}: controller: {err}") from None


def _controller_from_dict(table, source: str) -> tuple[ControllerConfig, float]:
    if not isinstance(table, dict):
        raise ValueError(f"{source}: [controller] must be a table")
    _check_keys(table, _CONTROLLER_KEYS, "[controller]", source)
    structure = _string(_require(table, "structure", "[controller]", source), "controller.structure",
                        source)
    delay = float(check_leaf("controller.compensated_delay_s",
                             _require(table, "compensated_delay_s", "[controller]", source), (),
                             non_negative=True))
    velocity = _string(table.get("velocity", "difference"), "controller.velocity", source)
    cutoff = table.get("velocity_cutoff_hz")
    if cutoff is not None:
        cutoff = float(check_leaf("controller.velocity_cutoff_hz", cutoff, (), positive=True))
    iters = table.get("fk_iterations", ControllerConfig.fk_iterations)
    if not isinstance(iters, int) or isinstance(iters, bool) or iters < 1:
        raise ValueError(f"{source}: controller.fk_iterations must be a positive integer, got {iters!r}")
    friction = table.get("friction_compensation", False)  # absent (older files): off
    if not isinstance(friction, bool):
        raise ValueError(f"{source}: controller.friction_compensation must be true or false, got "
                         f"{friction!r}")
    rounding = _string(table.get("torque_rounding", "nearest"), "controller.torque_rounding",
                       source)  # absent (older files): each command rounded on its own
    try:
        return ControllerConfig(fk_iterations=iters, velocity=velocity, cutoff_hz=cutoff,
                                structure=structure, friction_compensation=friction,
                                torque_rounding=rounding), delay
    except ValueError as err:
        raise ValueError(f"{source}: controller: {err}") from None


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
    validity = {"delays_s": [float(d) for d in gf.delays_s],
                "workspace_lower": [float(v) for v in gf.workspace_lower],
                "workspace_upper": [float(v) for v in gf.workspace_upper],
                "serial_margin": float(gf.serial_margin),
                "parallel_margin": float(gf.parallel_margin)}
    if gf.test_load is not None:
        validity["test_load"] = [float(v) for v in gf.test_load]
    return _with_digests({
        "schema": GAINS_SCHEMA,
        "damping_law": g.damping_law,
        "kp": np.asarray(g.kp, dtype=np.float64).tolist(),
        "zeta": np.asarray(g.zeta, dtype=np.float64).tolist(),
        "control_period_s": float(gf.control_period_s),
        "controller": _controller_to_dict(gf.controller, gf.compensated_delay_s,
                                          gf.delay_estimate),
        "validity": validity,
        "provenance": {"params_sha256": gf.params_sha256, "tool_version": gf.tool_version,
                       "created": gf.created, "command": gf.command},
        "metrics": {k: (np.asarray(v).tolist() if k not in _COUNT_METRICS else int(v))
                    for k, v in gf.metrics.items()},
    })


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
    if schema not in (GAINS_SCHEMA, GAINS_SCHEMA_V1):
        raise ValueError(f"{source}: schema must be {GAINS_SCHEMA!r} (or the older "
                         f"{GAINS_SCHEMA_V1!r}), got {schema!r}")
    v1 = schema == GAINS_SCHEMA_V1
    top = ("schema", "damping_law", "kp", "zeta", "control_period_s", "validity", "provenance",
           "metrics") + (() if v1 else ("controller",))
    _check_keys(data, top, "the top level", source)
    controller, compensated = ((ControllerConfig(), 0.0) if v1 else
                               _controller_from_dict(_require(data, "controller", "the top level", source),
                                                     source))
    estimate = None if v1 else _estimate_from_dict(data["controller"], source)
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
    _check_keys(validity, _VALIDITY_KEYS[:3] if v1 else _VALIDITY_KEYS, "[validity]", source)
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
    margins = []
    for key in ("serial_margin", "parallel_margin"):
        value = 0.0 if v1 else _require(validity, key, "[validity]", source)
        margins.append(float(check_leaf(f"validity.{key}", value, (), non_negative=True)))
    load = validity.get("test_load")
    if load is not None:
        load = tuple(check_leaf("validity.test_load", load, (4,), positive=True).tolist())
    prov = _require(data, "provenance", "the top level", source)
    if not isinstance(prov, dict):
        raise ValueError(f"{source}: [provenance] must be a table")
    _check_keys(prov, _PROVENANCE_KEYS, "[provenance]", source)
    edited = edited_keys(data, source)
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
        metrics[key] = int(arr) if key in _COUNT_METRICS else (arr if arr.ndim else float(arr))
    return GainsFile(
        gains=gains, control_period_s=period, delays_s=tuple(float(d) for d in delays),
        workspace_lower=tuple(lower.tolist()), workspace_upper=tuple(upper.tolist()),
        params_sha256=sha,
        tool_version=_string(_require(prov, "tool_version", "[provenance]", source),
                             "tool_version", source),
        created=_string(_require(prov, "created", "[provenance]", source), "created", source),
        command=_string(_require(prov, "command", "[provenance]", source), "command", source),
        metrics=metrics, controller=controller, compensated_delay_s=compensated,
        delay_estimate=estimate, serial_margin=margins[0],
        parallel_margin=margins[1], test_load=load, edited=edited)


def load_gains(path) -> GainsFile:
    """Read and validate a gains file (schema ragnar-gains/2, or /1 as the `estimate` structure
    without stated margins): ValueError naming the field."""
    return gains_file_from_dict(read_toml(path), source=str(path))


def save_gains(gf: GainsFile, path) -> None:
    """Write a gains file that `load_gains` reads back exactly."""
    data = gains_file_to_dict(gf)
    gains_file_from_dict(data, source="gains to save")  # never write a file we would reject
    write_atomic(path, tomli_w.dumps(data).encode())


# ---------------------------------------------------------------- provenance, signal logs

def write_atomic(path, data: bytes) -> None:
    """Write `data` to a temporary file beside `path`, then rename it over `path`: a failure
    leaves the previous file (or none). The file gets the mode of the file it replaces, or that
    of any new file (0o666 less the umask), not the temporary file's private 0o600."""
    path = Path(path)
    try:
        mode = path.stat().st_mode & 0o7777
    except FileNotFoundError:
        mode = 0o666 & ~_umask()
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _umask() -> int:
    current = os.umask(0)
    os.umask(current)
    return current


@contextlib.contextmanager
def staged_output(out):
    """A folder to write the files of `out` into, so that `out` ends complete or untouched.

    The block writes into a staging folder beside `out` (created at once, so an unwritable
    `out` is found before any work). When the block ends without an exception, each staged
    file replaces its namesake in `out` (created if missing; other files there are kept), with
    Ctrl-C held off for those renames; otherwise the staging folder is removed and `out` is
    as it was. Yields the staging folder's Path."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"output folder {out} exists and is not a folder")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        stage = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.staging-"))
    except OSError as err:
        raise ValueError(f"cannot write the output folder {out}: {err.strerror or err}") from None
    try:
        os.chmod(stage, 0o777 & ~_umask())
        yield stage
        with _interrupts_deferred():
            if not out.exists():
                os.rename(stage, out)
                return
            for src in sorted(stage.rglob("*")):
                dst = out / src.relative_to(stage)
                if src.is_dir():
                    dst.mkdir(exist_ok=True)
                else:
                    os.replace(src, dst)
    finally:
        if stage.exists():
            _remove_tree(stage)


def _remove_tree(folder: Path) -> None:
    import shutil

    shutil.rmtree(folder, ignore_errors=True)


@contextlib.contextmanager
def _interrupts_deferred():
    """SIGINT and SIGTERM received in the block take effect after it (main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    received = []
    handlers = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        handlers[sig] = signal.signal(sig, lambda s, f: received.append(s))
    try:
        yield
    finally:
        for sig, h in handlers.items():
            signal.signal(sig, h)
        if received:
            if received[0] == signal.SIGINT:
                raise KeyboardInterrupt
            os.kill(os.getpid(), received[0])


def load_provenance(path) -> dict:
    """The [provenance] table of a parameter file ({} when it has none)."""
    return dict(read_toml(path).get("provenance", {}))


def file_sha256(path) -> str:
    """sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


#: Keys of a HIL signal log (`hil.loop.SignalLog.save`) that identification needs.
SIGNAL_KEYS = ("t_s", "counts", "theta", "tau_cmd_nm", "torque_permille", "tpdo_fresh", "pose")


class Signals(NamedTuple):
    """A validated signal log: N cycles of 4 drives, in the units of `hil.loop.SignalLog`."""

    source: str  # the path it was read from
    sha256: str  # of the file
    t_s: np.ndarray  # (N,) s, strictly increasing
    counts: np.ndarray  # (N, 4) encoder counts (motor side)
    theta: np.ndarray  # (N, 4) rad, arm angles
    tau_cmd_nm: np.ndarray  # (N, 4) N m requested (before clamping; NaN where none)
    torque_permille: np.ndarray  # (N, 4) per mille of rated torque, what was sent
    tpdo_fresh: np.ndarray  # (N, 4) bool, the feedback of that cycle arrived in time
    pose: np.ndarray  # (N, 4) the controller's pose estimate (NaN where none)
    meta: dict  # meta_* entries, without the prefix
    late: np.ndarray  # (N,) bool, the loop held the last torque (all False if not logged)
    delay_s: np.ndarray  # (N,) s from the encoder sample (SYNC) to its torque going out
    # (NaN where not logged)


def save_signals(path, arrays: dict, meta: dict) -> None:
    """Write a signal log in the layout of `hil.loop.SignalLog.save` (NPZ, meta_ keys for
    `meta`), atomically."""
    data = {key: np.asarray(value) for key, value in arrays.items()}
    data.update({f"meta_{key}": np.asarray(value) for key, value in meta.items()})
    buf = io.BytesIO()
    np.savez(buf, **data)
    write_atomic(path, buf.getvalue())


def load_signals(path, drive=None, n_drives: int = 4, for_identification: bool = True) -> Signals:
    """Read and validate a HIL signal log (NPZ). Refuses, with a ValueError that names the
    file and the problem: an unreadable or truncated file, missing keys, wrong shapes or
    number of drives, too few cycles, non-finite or non-monotonic time, non-finite angles or
    torques, angles that disagree with the counts, a dry run (no torque was sent), and, when
    `drive` (a ragnar_jax Drive) is given, drive units other than its own. Fields that can
    contradict each other are checked against each other (`_check_consistent`): the steps of
    t_s against meta period_s, the per-mille torques against tau_cmd_nm and the torque limit,
    delay_s against the cycle. With for_identification False (a log read to be shown or
    exported) only the structure is checked: shapes, keys and finite, increasing time."""
    source = str(path)
    try:
        with np.load(path, allow_pickle=False) as npz:
            data = {key: npz[key] for key in npz.files}
    except FileNotFoundError:
        raise ValueError(f"{source}: no such signal log") from None
    except (OSError, EOFError, ValueError, zipfile.BadZipFile, zlib.error) as err:
        raise ValueError(f"{source}: not a readable NPZ signal log (truncated or corrupt?): "
                         f"{err}") from None
    missing = [key for key in SIGNAL_KEYS if key not in data]
    if missing:
        raise ValueError(f"{source}: missing key(s) {missing}; a signal log of hil.loop has "
                         f"{list(SIGNAL_KEYS)}")
    t = np.asarray(data["t_s"])
    if t.ndim != 1 or not np.issubdtype(t.dtype, np.number):
        raise ValueError(f"{source}: t_s must be a 1-d array of seconds, got shape {t.shape}")
    n = t.shape[0]
    if n < 10 and for_identification:
        raise ValueError(f"{source}: only {n} cycles logged; too few to identify anything")
    for key in SIGNAL_KEYS[1:]:
        arr = np.asarray(data[key])
        if arr.ndim != 2 or arr.shape[0] != n:
            raise ValueError(f"{source}: {key} has shape {arr.shape}, expected ({n}, "
                             f"{n_drives}) like t_s ({n} cycles)")
        if arr.shape[1] != (4 if key == "pose" else n_drives):
            raise ValueError(f"{source}: {key} has {arr.shape[1]} columns, expected "
                             f"{4 if key == 'pose' else n_drives} "
                             f"({'x, y, z, phi' if key == 'pose' else 'one per drive'})")
    if not np.all(np.isfinite(t)):
        raise ValueError(f"{source}: t_s holds NaN or inf at cycle "
                         f"{int(np.argmin(np.isfinite(t)))}")
    steps = np.diff(t)
    if np.any(steps <= 0):
        k = int(np.argmax(steps <= 0))
        raise ValueError(f"{source}: t_s is not strictly increasing at cycle {k + 1} "
                         f"({t[k]!r} -> {t[k + 1]!r} s)")
    theta = np.asarray(data["theta"], dtype=np.float64)
    permille = np.asarray(data["torque_permille"], dtype=np.float64)
    for key, arr in (("theta", theta), ("torque_permille", permille),
                     ("counts", np.asarray(data["counts"], dtype=np.float64))):
        bad = ~np.isfinite(arr)
        if bad.any():
            k, i = np.argwhere(bad)[0]
            raise ValueError(f"{source}: {key} holds NaN or inf (cycle {k}, drive {i + 1})")
    late = np.asarray(data.get("late", np.zeros(n, bool)))
    if late.shape != (n,):
        raise ValueError(f"{source}: late has shape {late.shape}, expected ({n},)")
    late = late.astype(bool)
    meta = {key[5:]: data[key] for key in data if key.startswith("meta_")}
    if bool(np.asarray(meta.get("dry_run", False))) and for_identification:
        raise ValueError(f"{source}: a dry run (zero torque was sent); nothing to identify")
    units = {"counts_per_rev": "counts_per_rev", "belt_ratio": "belt_ratio",
             "rated_torque_nm": "rated_torque"}
    if drive is not None:
        for key, field_ in units.items():
            if key in meta:
                logged, ours = float(np.asarray(meta[key])), float(np.asarray(getattr(drive, field_)))
                if not np.isclose(logged, ours, rtol=1e-9):
                    raise ValueError(f"{source}: logged with {key} = {logged:g}, but the robot "
                                     f"parameters have drive.{field_} = {ours:g}")
        per_rad = float(np.asarray(drive.counts_per_rev * drive.belt_ratio)) / (2 * np.pi)
        offsets = np.asarray(meta.get("zero_offset_counts", np.zeros(n_drives)), dtype=np.float64)
        if offsets.shape != (n_drives,):
            raise ValueError(f"{source}: meta zero_offset_counts has shape {offsets.shape}, "
                             f"expected ({n_drives},)")
        expect = (np.asarray(data["counts"], dtype=np.float64) - offsets) / per_rad
        off = np.abs(expect - theta)
        if off.max() > 0.5 / per_rad:
            k, i = np.unravel_index(np.argmax(off), off.shape)
            raise ValueError(f"{source}: theta disagrees with counts at cycle {k}, drive "
                             f"{i + 1} ({theta[k, i]:.6f} rad against {expect[k, i]:.6f} rad "
                             f"from the counts): mismatched drive units or a corrupt log")
    delay = np.asarray(data.get("delay_s", np.full(n, np.nan)), dtype=np.float64)
    tau_cmd = np.asarray(data["tau_cmd_nm"], dtype=np.float64)
    if for_identification:
        _check_consistent(source, t, permille, tau_cmd, delay, late, meta, drive)
    return Signals(source, file_sha256(path), t.astype(np.float64),
                   np.asarray(data["counts"]), theta, tau_cmd, permille,
                   np.asarray(data["tpdo_fresh"], dtype=bool),
                   np.asarray(data["pose"], dtype=np.float64), meta, late, delay)


def _check_consistent(source, t, permille, tau_cmd, delay, late, meta, drive) -> None:
    """ValueError naming both fields where a signal log contradicts itself: t_s steps other
    than meta period_s (the loop logs t_s = k * period_s); a per-mille torque other than
    tau_cmd_nm rounded to the drive's step (rated torque x belt ratio / 1000, from the log's
    meta or `drive`) where tau_cmd_nm is finite, within the limit and the cycle sent it (not
    late, not the cycle that tripped); a per-mille torque beyond meta torque_limit_permille;
    a delay_s that is negative or not one per cycle."""
    n = t.shape[0]
    if "period_s" in meta:
        period = float(np.asarray(meta["period_s"]))
        steps = np.diff(t)
        off = np.abs(steps - period)
        if not period > 0 or off.max() > 1e-6 * period:
            k = int(np.argmax(off))
            raise ValueError(f"{source}: t_s steps by {steps[k]:.9g} s at cycle {k + 1} but "
                             f"meta_period_s is {period:.9g} s; the loop logs t_s = k * "
                             f"period_s, so the two contradict each other")
    limit = float(np.asarray(meta.get("torque_limit_permille", np.inf)))
    if np.any(np.abs(permille) > limit):
        k, i = np.argwhere(np.abs(permille) > limit)[0]
        raise ValueError(f"{source}: torque_permille {permille[k, i]:g} (cycle {k}, drive "
                         f"{i + 1}) is beyond meta_torque_limit_permille {limit:g}")
    rated = meta.get("rated_torque_nm", None if drive is None else drive.rated_torque)
    belt = meta.get("belt_ratio", None if drive is None else drive.belt_ratio)
    if rated is not None and belt is not None:
        step = float(np.asarray(rated)) * float(np.asarray(belt)) / 1000.0
        with np.errstate(invalid="ignore"):
            asked = tau_cmd / step
            sent = np.isfinite(asked) & (np.abs(asked) <= limit) & ~late[:, None]
        if str(np.asarray(meta.get("trip", ""))):
            sent[-1] = False  # the cycle that tripped sent no torque
        off = np.where(sent, np.abs(permille - asked), 0.0)
        if off.max() > 0.5 + 1e-6:
            k, i = np.unravel_index(np.argmax(off), off.shape)
            raise ValueError(f"{source}: torque_permille {permille[k, i]:g} (cycle {k}, drive "
                             f"{i + 1}) is not tau_cmd_nm {tau_cmd[k, i]:.6g} N m in steps of "
                             f"{step:.6g} N m (rated torque x belt ratio / 1000: "
                             f"{asked[k, i]:.6g} per mille); the two fields contradict each other")
    if delay.shape != (n,):
        raise ValueError(f"{source}: delay_s has shape {delay.shape}, expected ({n},) like t_s")
    if np.any(delay < 0) or np.any(np.isinf(delay)):
        k = int(np.argmax((delay < 0) | np.isinf(delay)))
        raise ValueError(f"{source}: delay_s is {delay[k]!r} s at cycle {k}; a torque goes "
                         f"out after its sample, so delay_s must be finite and >= 0")


# ---------------------------------------------------------------- plan files

PLAN_SCHEMA = "ragnar-plan/1"


@dataclass(frozen=True)
class PlanFile:
    """A designed pick-and-place plan with where it holds, where it came from and how it did.

    plan: the `ragnar_jax.plan.Plan` (waypoints, timing, phases and their impedance schedule,
        contact, payload, margins, control period).
    controller: the ControllerConfig the runner executes; compensated_delay_s its tau_c, or
        delay_estimate (not None) its estimate of the delay it measures, as `GainsFile`.
    validity: delays_s and payloads_kg (tuples) it was verified with (the margins are the
        plan's own; the workspace box is the robot's, stated in the file).
    provenance: params_sha256, tool_version, created (ISO 8601), command.
    metrics: figures of the verification (`PLAN_METRIC_KEYS`), SI units.
    """

    plan: Plan
    delays_s: tuple
    payloads_kg: tuple
    params_sha256: str
    tool_version: str
    created: str
    command: str
    metrics: dict = field(default_factory=dict)
    controller: ControllerConfig = ControllerConfig()
    compensated_delay_s: float = 0.0
    edited: tuple | None = ()  # keys edited since verification (`edited_keys`); None: no digests
    delay_estimate: DelayEstimate | None = None  # None: the fixed compensated_delay_s


#: [metrics] of a plan file: scalars >= 0 (s, m, N, fractions, counts)
PLAN_METRIC_KEYS = ("cycle_time_s", "bound_time_s", "bound_ratio", "bound_time_heaviest_s",
                    "bound_ratio_heaviest", "worst_place_error_m",
                    "worst_peak_force_n", "peak_torque_over_limit", "worst_tracking_error_m",
                    "divergences", "held_out_pairs", "force_limit_n", "place_error_limit_m",
                    "exact_delay_worst_place_error_m", "exact_delay_worst_peak_force_n")
_PLAN_TOP = ("schema", "control_period_s", "damping_law", "payload_kg", "controller",
             "waypoints", "timing", "schedule", "contact", "validity", "provenance", "metrics")


def plan_file_to_dict(pf: PlanFile) -> dict:
    p = pf.plan
    if not isinstance(p, Plan):
        raise ValueError(f"plan file: plan must be a ragnar_jax.plan.Plan, got {type(p).__name__}")
    m = p.motion
    lst = lambda a: np.asarray(a, dtype=np.float64).tolist()  # noqa: E731
    return _with_digests({
        "schema": PLAN_SCHEMA,
        "control_period_s": float(p.control_period),
        "damping_law": p.damping_law,
        "payload_kg": float(p.payload),
        "controller": _controller_to_dict(pf.controller, pf.compensated_delay_s,
                                          pf.delay_estimate),
        "waypoints": {"pose": lst(m.waypoints)},
        "timing": {"t_jerk_s": lst(m.t_jerk), "t_acc_s": lst(m.t_acc), "t_cruise_s": lst(m.t_cruise),
                   "phase_start_s": lst(p.phase_starts)},
        "schedule": {"phases": list(p.phase_names), "kp": lst(p.kp), "zeta": lst(p.zeta)},
        "contact": {k: (lst(v) if np.ndim(v) else float(v)) for k, v in p.contact._asdict().items()},
        "validity": {"serial_margin": float(p.margins.serial),
                     "parallel_margin": float(p.margins.parallel),
                     "delays_s": [float(d) for d in pf.delays_s],
                     "payloads_kg": [float(d) for d in pf.payloads_kg]},
        "provenance": {"params_sha256": pf.params_sha256, "tool_version": pf.tool_version,
                       "created": pf.created, "command": pf.command},
        "metrics": {k: (int(v) if k in ("divergences", "held_out_pairs") else float(v))
                    for k, v in pf.metrics.items()},
    })


def _table(data: dict, key: str, where: str, source: str, allowed) -> dict:
    table = _require(data, key, where, source)
    if not isinstance(table, dict):
        raise ValueError(f"{source}: [{key}] must be a table")
    _check_keys(table, allowed, f"[{key}]", source)
    return table


def _seconds_list(value, key: str, source: str) -> np.ndarray:
    if not isinstance(value, list) or not value:
        raise ValueError(f"{source}: {key} must be a non-empty list, got {value!r}")
    return check_leaf(key, value, (len(value),), non_negative=True)


def plan_file_from_dict(data: dict, params: RobotParams | None = None, *,
                        source: str = "plan file") -> PlanFile:
    """Validate a parsed plan file and its plan (`ragnar_jax.plan.check_plan` against
    `params`, default the model's defaults); every error names the file and the problem."""
    try:
        return _parse_plan(data, default_params() if params is None else params, source)
    except ValueError as err:
        msg = str(err)
        raise ValueError(msg if msg.startswith(source) else f"{source}: {msg}") from None


def _parse_plan(data: dict, params: RobotParams, source: str) -> PlanFile:
    if not isinstance(data, dict):
        raise ValueError(f"expected a TOML table, got {type(data).__name__}")
    schema = data.get("schema")
    if schema != PLAN_SCHEMA:
        raise ValueError(f"schema must be {PLAN_SCHEMA!r}, got {schema!r}"
                         + (" (not a plan file)" if schema is None else ""))
    _check_keys(data, _PLAN_TOP, "the top level", source)
    period = float(check_leaf("control_period_s", _require(data, "control_period_s", "the top level",
                                                          source), (), positive=True))
    law = _string(_require(data, "damping_law", "the top level", source), "damping_law", source)
    payload = check_leaf("payload_kg", _require(data, "payload_kg", "the top level", source), (),
                         non_negative=True)
    controller, compensated = _controller_from_dict(
        _require(data, "controller", "the top level", source), source)
    estimate = _estimate_from_dict(data["controller"], source)
    pose = _require(_table(data, "waypoints", "the top level", source, ("pose",)), "pose",
                    "[waypoints]", source)
    n = len(pose) if isinstance(pose, list) else 0
    if n < 2:
        raise ValueError(f"waypoints.pose must be a list of at least 2 poses (x, y, z, phi), got "
                         f"{pose!r}")
    # NaN is checked by the plan check with the waypoint's index
    w = np.asarray(pose, dtype=np.float64) if all(isinstance(r, list) and len(r) == 4 for r in pose) \
        else None
    if w is None:
        raise ValueError("waypoints.pose: every pose must be a list of 4 numbers (x, y, z, phi)")
    s = n - 1
    timing = _table(data, "timing", "the top level", source,
                    ("t_jerk_s", "t_acc_s", "t_cruise_s", "phase_start_s"))
    durations = {}
    for key in ("t_jerk_s", "t_acc_s", "t_cruise_s"):
        arr = np.asarray(_require(timing, key, "[timing]", source), dtype=np.float64)
        if arr.shape != (s,):
            raise ValueError(f"timing.{key}: expected {s} durations, one per segment, got shape "
                             f"{arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"timing.{key}: NaN or inf in {arr.tolist()}")
        if np.any(arr < 0):
            raise ValueError(f"timing.{key}: negative duration in {arr.tolist()} (time must not "
                             f"run backwards)")
        durations[key] = arr
    motion = tr.Motion(w, durations["t_jerk_s"], durations["t_acc_s"], durations["t_cruise_s"])
    if "phase_start_s" in timing:
        starts = np.asarray(timing["phase_start_s"], dtype=np.float64)
        if starts.shape != (s + 1,) or not np.all(np.isfinite(starts)):
            raise ValueError(f"timing.phase_start_s: expected {s + 1} finite times, got "
                             f"{np.asarray(timing['phase_start_s']).tolist()}")
        back = np.flatnonzero(np.diff(starts) < 0)
        if len(back):
            k = int(back[0])
            raise ValueError(f"timing.phase_start_s is not monotonic: {starts[k]} s then "
                             f"{starts[k + 1]} s at phase {k + 1}")
        own = np.asarray(tr.segment_starts(motion))
        if not np.allclose(starts, own, rtol=0.0, atol=1e-9):
            raise ValueError(f"timing.phase_start_s {starts.tolist()} disagrees with the segment "
                             f"durations, which give {own.tolist()}")
    sched = _table(data, "schedule", "the top level", source, ("phases", "kp", "zeta"))
    phases = _require(sched, "phases", "[schedule]", source)
    if not isinstance(phases, list) or not all(isinstance(p, str) for p in phases):
        raise ValueError(f"schedule.phases must be a list of names, got {phases!r}")
    kp = check_leaf("schedule.kp", _require(sched, "kp", "[schedule]", source), (len(phases), 4))
    zeta = check_leaf("schedule.zeta", _require(sched, "zeta", "[schedule]", source),
                      (len(phases), 4))
    ctab = _table(data, "contact", "the top level", source, Contact._fields)
    contact = Contact(**{k: _require(ctab, k, "[contact]", source) for k in Contact._fields})
    val = _table(data, "validity", "the top level", source,
                 ("serial_margin", "parallel_margin", "delays_s", "payloads_kg"))
    margins = Margins(*(float(check_leaf(f"validity.{k}", _require(val, k, "[validity]", source),
                                         (), non_negative=True))
                        for k in ("serial_margin", "parallel_margin")))
    delays = _seconds_list(_require(val, "delays_s", "[validity]", source), "validity.delays_s",
                           source)
    payloads = _seconds_list(_require(val, "payloads_kg", "[validity]", source),
                             "validity.payloads_kg", source)
    prov = _table(data, "provenance", "the top level", source, _PROVENANCE_KEYS)
    edited = edited_keys(data, source)
    sha = _string(_require(prov, "params_sha256", "[provenance]", source), "params_sha256", source)
    if len(sha) != 64 or any(c not in "0123456789abcdef" for c in sha):
        raise ValueError(f"provenance.params_sha256 must be 64 hex digits, got {sha!r}")
    metrics_in = data.get("metrics", {})
    if not isinstance(metrics_in, dict):
        raise ValueError("[metrics] must be a table")
    _check_keys(metrics_in, PLAN_METRIC_KEYS, "[metrics]", source)
    metrics = {}
    for key, value in metrics_in.items():
        arr = check_leaf(f"metrics.{key}", value, (), non_negative=True)
        metrics[key] = int(arr) if key in ("divergences", "held_out_pairs") else float(arr)
    plan = Plan(motion, kp, zeta, contact, payload, tuple(phases), law, margins, period)
    plan = check_plan(params, plan)
    return PlanFile(plan=plan, delays_s=tuple(delays.tolist()), payloads_kg=tuple(payloads.tolist()),
                    params_sha256=sha,
                    tool_version=_string(_require(prov, "tool_version", "[provenance]", source),
                                         "tool_version", source),
                    created=_string(_require(prov, "created", "[provenance]", source), "created",
                                    source),
                    command=_string(_require(prov, "command", "[provenance]", source), "command",
                                    source),
                    metrics=metrics, controller=controller, compensated_delay_s=compensated,
                    edited=edited, delay_estimate=estimate)


def load_plan(path, params: RobotParams | None = None) -> PlanFile:
    """Read and validate a plan file (schema ragnar-plan/1), refusing, with a ValueError that
    names the file and the problem, a bad schema or field and everything `plan.check_plan`
    refuses against `params` (default the model's defaults): NaN, non-monotonic time, a
    waypoint outside the workspace box, a path through or too near a singularity."""
    return plan_file_from_dict(read_toml(path), params, source=str(path))


def save_plan(path, plan_file: PlanFile, params: RobotParams | None = None) -> None:
    """Write a plan file that `load_plan` reads back exactly; a plan it would refuse is not
    written (ValueError). Atomic."""
    data = plan_file_to_dict(plan_file)
    plan_file_from_dict(data, params, source="plan to save")
    write_atomic(path, tomli_w.dumps(data).encode())
