"""MPC presets: the paper's Tables 1-2, the shipped tuned ones, and preset files.

A preset file (JSON, schema ``mpclab.preset/1``) holds the :class:`MPCConfig` fields in the
run record's units (SI: m, rad, rad/s; the same as a run record's ``config.mpc``) and where
they came from::

    {"schema": "mpclab.preset/1", "controller": "ampc",
     "mpc": {"prediction_horizon": 8, "output_weights": [...], ...},
     "provenance": {"study": ..., "trial": 41, "objectives": {...}, "moves": ..., ...}}

Fields left out keep the paper's values. A run record (``mpclab.run/1``) is read as a preset
too (its ``config.mpc``). :func:`load_preset` is the one way the CLI and the page load one;
every refusal is a :class:`~mpclab.core.errors.ConfigError` naming the field.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from mpclab.core.controllers import CONTROLLER_NAMES, MPCConfig
from mpclab.core.errors import ConfigError

PRESET_SCHEMA = "mpclab.preset/1"
RUN_SCHEMA = "mpclab.run/1"
#: Names that stand for a preset rather than a file.
PRESET_NAMES = ("paper", "tuned")
_FIELDS = {f.name: f for f in dataclasses.fields(MPCConfig)}
#: tuple fields that may be null (None: the URDF's limits, the start pose)
_NULLABLE = ("mv_max", "linearization_q")


@dataclass(frozen=True)
class Preset:
    """A loaded preset: the configuration, the controller it was made for (None: any) and
    its provenance (empty for the paper's)."""

    mpc: MPCConfig
    controller: str | None = None
    provenance: dict[str, Any] = field(default_factory=dict)
    source: str = ""


def tuned_preset_path(controller: str) -> Path:
    """The shipped tuned preset of a controller (package data of ``mpclab.core``)."""
    return Path(str(resources.files("mpclab.core") / "tuned_presets" / f"tuned-{controller}.json"))


def mpc_from_dict(fields: Any, where: str = "mpc") -> MPCConfig:
    """An :class:`MPCConfig` from a dict of its fields (lists for the tuple fields), the
    others at the paper's values. Raises :class:`ConfigError` naming the first bad field."""
    if not isinstance(fields, dict):
        raise ConfigError(where, "expected an object of MPCConfig fields")
    kwargs: dict[str, Any] = {}
    for key, value in fields.items():
        f = _FIELDS.get(key)
        if f is None:
            raise ConfigError(str(key), "not an MPCConfig field")
        default = f.default
        if isinstance(default, tuple) or key in _NULLABLE:
            if value is None and key in _NULLABLE:
                kwargs[key] = None
                continue
            if not isinstance(value, list):
                raise ConfigError(key, "expected a list of 6 numbers")
            if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
                raise ConfigError(key, "values must be finite numbers")
            kwargs[key] = tuple(float(v) for v in value)
        elif isinstance(default, bool) or isinstance(value, bool):
            raise ConfigError(key, f"expected {type(default).__name__}, got {value!r}")
        elif isinstance(default, int):
            if not isinstance(value, int):
                raise ConfigError(key, f"must be an integer, got {value!r}")
            kwargs[key] = value
        elif isinstance(default, float):
            if not isinstance(value, (int, float)):
                raise ConfigError(key, f"must be a number, got {value!r}")
            kwargs[key] = float(value)
        else:
            if not isinstance(value, str):
                raise ConfigError(key, f"must be a string, got {value!r}")
            kwargs[key] = value
    return MPCConfig(**kwargs)  # validate_config: ConfigError naming the field


def parse_preset(data: Any, source: str = "") -> Preset:
    """A :class:`Preset` from parsed JSON: a preset or a run record."""
    if not isinstance(data, dict):
        raise ConfigError("preset", "a preset is a JSON object")
    schema = data.get("schema")
    if schema == RUN_SCHEMA:
        config = data.get("config")
        if not isinstance(config, dict):
            raise ConfigError("config", "the run record has no config object")
        controller = config.get("controller")
        return Preset(mpc_from_dict(config.get("mpc"), "config.mpc"), controller, {}, source)
    if schema != PRESET_SCHEMA:
        raise ConfigError("schema", f"expected {PRESET_SCHEMA!r} (or a run record), got {schema!r}")
    controller = data.get("controller")
    if controller is not None and controller not in CONTROLLER_NAMES:
        raise ConfigError("controller", f"unknown {controller!r}; one of {CONTROLLER_NAMES}")
    provenance = data.get("provenance") or {}
    if not isinstance(provenance, dict):
        raise ConfigError("provenance", "expected an object")
    return Preset(mpc_from_dict(data.get("mpc", {})), controller, provenance, source)


def read_preset(path_or_name: str | Path, controller: str) -> Preset:
    """The preset ``path_or_name`` names for ``controller``: ``"paper"`` (Tables 1-2),
    ``"tuned"`` (the shipped tuned preset of that controller) or a file. Nothing is changed
    anywhere: a bad file raises :class:`ConfigError` naming the field."""
    if controller not in CONTROLLER_NAMES:
        raise ConfigError("controller", f"unknown {controller!r}; one of {CONTROLLER_NAMES}")
    name = str(path_or_name)
    if name == "paper":
        return Preset(MPCConfig(), None, {"source": "the paper's Tables 1-2"}, "paper")
    path = tuned_preset_path(controller) if name == "tuned" else Path(name)
    try:
        text = path.read_text()
    except FileNotFoundError:
        what = f"no tuned preset shipped for {controller}" if name == "tuned" else "no such file"
        raise ConfigError("preset", f"{what}: {path}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError("preset", f"cannot read {path}: {exc}") from None
    return loads_preset(text, source=name)


def loads_preset(text: str | bytes, source: str = "") -> Preset:
    """A :class:`Preset` from a JSON text (an upload, a file's contents)."""
    try:
        data = json.loads(text)
    except (ValueError, UnicodeDecodeError) as exc:
        raise ConfigError("preset", f"not JSON: {exc}") from None
    return parse_preset(data, source)


def load_preset(path_or_name: str | Path, controller: str) -> MPCConfig:
    """The :class:`MPCConfig` of a preset (see :func:`read_preset`)."""
    return read_preset(path_or_name, controller).mpc


def preset_dict(
    mpc: MPCConfig, controller: str | None, provenance: dict[str, Any] | None = None
) -> dict[str, Any]:
    """The JSON object of a preset file."""
    return {
        "schema": PRESET_SCHEMA,
        "controller": controller,
        "mpc": json.loads(json.dumps(mpc.to_dict())),  # tuples as lists
        "provenance": provenance or {},
    }
