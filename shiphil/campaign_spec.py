"""Campaign files and their cases: validation, expansion, seeding, success.

Pure: no Ray, no results written. A campaign file (TOML) names a base
scenario and how the cases differ from it::

    name = "robustness"
    scenario = "../scenarios/paper_line.toml"   # relative to this file
    mode = "offline"                            # or "lockstep"
    duration_s = 150.0                          # optional
    controllers = ["nftsmc", "smc"]
    seed = 1
    samples = 200

    [grid]                                      # dotted path -> list; the product is taken
    "environment.current.speed_m_s" = [0.0, 0.5, 1.0]

    [random]                                    # dotted path -> [lo, hi], uniform
    "initial_state.x_m" = [-50.0, 50.0]

    [success]                                   # metric -> bound
    final_error_m = { max = 0.5 }

    [[case]]                                    # explicit cases (optional)
    description = "circle, R = 100 m"
    trajectory = { kind = "circle", radius_m = 100.0, omega_rad_s = 0.015 }

Cases are every explicit case (or the base alone) x every grid point x every
draw; each runs with every controller. Draw j is the same for every grid point
and explicit case (common random numbers: the grid points are compared on the
same initial states). A dotted path goes into the scenario as
:func:`shipbase.config.load_scenario_dotted` applies it; a table value at a
typed section (``environment.current = {...}``) sets those fields, at a free
table (``trajectory``, ``can.options``) it replaces the table whole.

Seeds: the draws come from ``SeedSequence(seed, spawn_key=(0,))``; case i's
scenario seed (sensor noise, Gauss-Markov forces) is the first word of
``SeedSequence(seed, spawn_key=(1, i))``, unless the case sets ``seed``
itself. Both controllers of a case share its seed and its ``case_id``.

Statuses: "ok" (every success bound holds), "failed" (one does not), "error"
(the case raised, timed out or gave a non-finite metric), "infeasible" (the
feasibility check, autopilot/feasibility.py, found before the run that the
ship cannot follow the reference with its actuators; not run). The success
rate of a controller is ok / (ok + failed + error): "infeasible" counts
neither way.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal, Mapping, Sequence

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from shipbase.config import (
    KEY_FILE_FIELDS,
    ConfigError,
    ControllerConfig,
    OverrideError,
    Scenario,
    _read_toml,
    load_scenario_dotted,
)
from shiphil.metrics import METRIC_KEYS

STATUSES = ("ok", "failed", "error", "infeasible")
COUNTED = ("ok", "failed", "error")  # the statuses a success rate is taken over


class CampaignError(ConfigError):
    """A mistake in a campaign file or its options: one line, exit 2."""


def controller_kinds() -> tuple[str, ...]:
    """The controller names the scenario schema accepts (``controller.kind``)."""
    return typing.get_args(ControllerConfig.model_fields["kind"].annotation)


# ------------------------------------------------------------- the file ----


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=False)


Finite = Annotated[float, Field(allow_inf_nan=False)]


class Bound(_Model):
    """A success bound on one metric: ``{ max = 120.0 }``, ``{ min = 0.0, max = 1.0 }``."""

    min: Finite | None = None
    max: Finite | None = None

    @model_validator(mode="after")
    def _check(self) -> "Bound":
        if self.min is None and self.max is None:
            raise ValueError("needs min or max")
        if self.min is not None and self.max is not None and self.min > self.max:
            raise ValueError(f"min {self.min!r} > max {self.max!r}")
        return self


class CampaignFile(_Model):
    name: Annotated[str, Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")]
    description: str = ""
    scenario: str
    mode: Literal["offline", "lockstep"] = "offline"
    duration_s: Annotated[float, Field(gt=0, allow_inf_nan=False)] | None = None
    controllers: list[str]
    seed: Annotated[int, Field(ge=0)] = 0
    samples: Annotated[int, Field(ge=0)] = 0
    timeout_s: Annotated[float, Field(gt=0, allow_inf_nan=False)] | None = None  # per case
    grid: dict[str, list[Any]] = {}
    random: dict[str, list[Any]] = {}
    success: dict[str, Bound] = {}
    case: list[dict[str, Any]] = []


def _loc_text(loc: Sequence[Any]) -> str:
    """('grid', 'a.b', 0) -> grid."a.b"[0]"""
    out = ""
    for p in loc:
        if isinstance(p, int):
            out += f"[{p}]"
        else:
            part = f'"{p}"' if "." in p or not p else p
            out += f".{part}" if out else part
    return out


def _format(file: str, exc: ValidationError) -> str:
    err = exc.errors(include_url=False)[0]
    loc = _loc_text(err["loc"])
    kind = err["type"]
    if kind == "missing":
        return f"{file}: {loc}: missing required field"
    if kind == "extra_forbidden":
        return f"{file}: {loc}: unknown field"
    msg = err["msg"]
    if msg.startswith("Value error, "):
        msg = msg[len("Value error, ") :]
    return f"{file}: {loc}: {err['input']!r}: {msg}"


# ---------------------------------------------------------------- cases ----


@dataclass(frozen=True)
class Case:
    """One case: its overrides (dotted path -> value, as written or drawn) and
    the scenario seed it runs with."""

    index: int
    case_id: str
    overrides: dict[str, Any]
    seed: int


def derive_seed(campaign_seed: int, index: int) -> int:
    """Case ``index``'s scenario seed: deterministic in (campaign seed, index)."""
    return int(np.random.SeedSequence(campaign_seed, spawn_key=(1, index)).generate_state(1)[0])


def draws(campaign_seed: int, ranges: Mapping[str, Sequence[float]], samples: int) -> list[dict[str, float]]:
    """``samples`` uniform draws of every [lo, hi] in ``ranges`` (in key order)."""
    if not ranges or samples == 0:
        return []
    rng = np.random.default_rng(np.random.SeedSequence(campaign_seed, spawn_key=(0,)))
    u = rng.random((samples, len(ranges)))
    keys = list(ranges)
    lo = np.array([float(ranges[k][0]) for k in keys])
    hi = np.array([float(ranges[k][1]) for k in keys])
    vals = lo + (hi - lo) * u
    return [{k: float(vals[j, i]) for i, k in enumerate(keys)} for j in range(samples)]


def _section_model(path: str):
    """The pydantic model a dotted path names when it is a typed section of
    the scenario (``environment.current``), else None (a value, a free table
    such as ``trajectory``, or an unknown name)."""
    model: Any = Scenario
    for part in path.split("."):
        fields = getattr(model, "model_fields", None)
        if fields is None or part not in fields:
            return None
        ann = fields[part].annotation
        model = ann if isinstance(ann, type) and issubclass(ann, BaseModel) else None
        if model is None:
            return None
    return model


def flatten(table: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """A [[case]] table's keys as dotted paths: a nested table at a typed
    section is walked into; anything else (a value, a free table) is a leaf."""
    out: dict[str, Any] = {}
    for key, value in table.items():
        path = f"{prefix}{key}"
        if isinstance(value, dict) and _section_model(path) is not None:
            out.update(flatten(value, path + "."))
        else:
            out[path] = value
    return out


def expand_cases(spec: CampaignFile) -> list[Case]:
    """Every case of the campaign, in a stable order: explicit case (or the
    base) x grid point (product in key order) x draw. Ids are ``c0000``...;
    the file alone decides them."""
    explicit = [flatten(c) for c in spec.case] or [{}]
    grid = [dict(zip(spec.grid, vals)) for vals in itertools.product(*spec.grid.values())] if spec.grid else [{}]
    drawn = draws(spec.seed, spec.random, spec.samples) or [{}]
    n = len(explicit) * len(grid) * len(drawn)
    width = max(4, len(str(n - 1)))
    cases = []
    for i, (e, g, d) in enumerate(itertools.product(explicit, grid, drawn)):
        ov = {**e, **g, **d}
        seed = ov["seed"] if "seed" in ov else derive_seed(spec.seed, i)
        cases.append(Case(i, f"c{i:0{width}d}", ov, int(seed)))
    return cases


# ------------------------------------------------------------- success ----


def evaluate(metrics: Mapping[str, Any], success: Mapping[str, Bound]) -> tuple[str, str]:
    """(status, message) of a case that ran: "error" for a non-finite metric,
    "failed" with the bounds that do not hold, else ("ok", "")."""
    for k, v in metrics.items():
        if isinstance(v, float) and not math.isfinite(v):
            return "error", f"metric {k} is {v}"
    missed = []
    for name, b in success.items():
        v = metrics.get(name)
        if v is None:
            missed.append(f"{name}: none" + (" (never converged)" if name == "convergence_time_s" else ""))
            continue
        if b.max is not None and v > b.max:
            missed.append(f"{name} = {v:.4g} > max {b.max:g}")
        if b.min is not None and v < b.min:
            missed.append(f"{name} = {v:.4g} < min {b.min:g}")
    return ("failed", "; ".join(missed)) if missed else ("ok", "")


def tally(statuses: Sequence[str]) -> dict[str, int]:
    return {s: sum(1 for x in statuses if x == s) for s in STATUSES}


def success_rate(statuses: Sequence[str]) -> float | None:
    """ok / (ok + failed + error); None when no case counts."""
    counted = [s for s in statuses if s in COUNTED]
    return sum(1 for s in counted if s == "ok") / len(counted) if counted else None


# -------------------------------------------------------------- loading ----


@dataclass(frozen=True)
class CampaignSpec:
    """A validated campaign: the file, its cases and each case's scenario."""

    file: Path
    data: CampaignFile
    scenario_path: Path
    cases: tuple[Case, ...]
    scenarios: tuple[Scenario, ...]
    sources: dict[str, str] = field(default_factory=dict)  # override key -> "case" | "grid" | "random"
    digest: str = ""

    @property
    def name(self) -> str:
        return self.data.name

    @property
    def controllers(self) -> tuple[str, ...]:
        return tuple(self.data.controllers)

    @property
    def override_keys(self) -> tuple[str, ...]:
        """The override columns, in order: explicit cases', grid's, random's."""
        return tuple(self.sources)

    def timeout_s(self, scenario: Scenario) -> float:
        """Per-case limit: the file's ``timeout_s``, else 60 s + the run's duration."""
        return self.data.timeout_s if self.data.timeout_s is not None else 60.0 + scenario.duration_s


def _check_file(data: CampaignFile, file: str) -> dict[str, tuple[str, str]]:
    """The rules pydantic cannot state; returns override key -> (source
    label for messages, source kind)."""
    kinds = controller_kinds()
    if not data.controllers:
        raise CampaignError(f"{file}: controllers: []: needs at least one controller")
    for i, c in enumerate(data.controllers):
        if c not in kinds:
            raise CampaignError(f"{file}: controllers[{i}]: {c!r}: not one of {', '.join(kinds)}")
        if data.controllers.index(c) != i:
            raise CampaignError(f"{file}: controllers[{i}]: {c!r}: listed twice")
    for name in data.success:
        if name not in METRIC_KEYS:
            raise CampaignError(f'{file}: success."{name}": unknown metric (one of {", ".join(METRIC_KEYS)})')
    if data.samples and not data.random:
        raise CampaignError(f"{file}: samples: {data.samples}: needs a [random] table to draw from")
    if data.random and not data.samples:
        raise CampaignError(f"{file}: random: needs samples >= 1 (how many draws)")
    keys: dict[str, tuple[str, str]] = {}

    def add(key: str, label: str, kind: str) -> None:
        if not key or any(not p for p in key.split(".")):
            raise CampaignError(f"{file}: {label}: empty key in a dotted path")
        if key in ("vessel_file",):
            raise CampaignError(f"{file}: {label}: set by the loader, not an override (override vessel or vessel.*)")
        for other, (olabel, okind) in keys.items():
            if okind == kind == "case":
                continue  # explicit cases are apart (one table's own keys are checked below)
            if other == key or other.startswith(key + ".") or key.startswith(other + "."):
                raise CampaignError(f"{file}: {label}: overlaps {olabel}: a path is set in one place only")
        keys.setdefault(key, (label, kind))

    for j, table in enumerate(data.case):
        flat = list(flatten(table))
        for key in flat:
            for other in flat:
                if other.startswith(key + "."):
                    raise CampaignError(f'{file}: case[{j}]."{other}": overlaps case[{j}]."{key}": '
                                        "a path is set in one place only")
            add(key, f'case[{j}]."{key}"', "case")
    for key, values in data.grid.items():
        if not values:
            raise CampaignError(f'{file}: grid."{key}": []: empty list')
        add(key, f'grid."{key}"', "grid")
    for key, rng in data.random.items():
        label = f'random."{key}"'
        ok = (len(rng) == 2 and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in rng)
              and all(math.isfinite(v) for v in rng))
        if not ok:
            raise CampaignError(f"{file}: {label}: {rng!r}: must be [lo, hi], two finite numbers")
        if rng[0] > rng[1]:
            raise CampaignError(f"{file}: {label}: {rng!r}: lo > hi")
        add(key, label, "random")
    return keys


def _override_message(file: str, exc: OverrideError, case: Case, labels: dict[str, tuple[str, str]],
                      data: CampaignFile) -> str:
    """One line naming the campaign file, the override at fault and its value."""
    fld = exc.field or ""
    owner = None
    for key in list(case.overrides) + (["duration_s"] if data.duration_s is not None else []):
        if fld and (fld == key or fld.startswith(key + ".") or key.startswith(fld + ".")):
            owner = key
            break
    if owner is None:
        return f"{file}: case {case.case_id}: {exc}"
    label = labels[owner][0] if owner in labels else "duration_s"
    kind = labels[owner][1] if owner in labels else ""
    if (fld == owner or owner.startswith(fld + ".")) and exc.reason.startswith("unknown field"):
        parent = fld.rsplit(".", 1)[0] if "." in fld else ""
        model = _section_model(parent) if parent else Scenario
        if model is not None:
            return f"{file}: {label}: unknown field ({parent or 'the scenario'} has {', '.join(model.model_fields)})"
    if fld == owner or owner.startswith(fld + "."):
        msg = f"{file}: {label}: {exc.reason}"
    else:  # deeper than the override: a field inside a table value
        msg = f"{file}: {label}: {fld}: {exc.reason}"
    if kind == "random":
        msg += f" (drawn from {list(data.random[owner])!r} for case {case.case_id})"
    return msg


def _digest(data: CampaignFile, cases: Sequence[Case], scenarios: Sequence[Scenario]) -> str:
    """What the results depend on: mode, controllers, bounds, every case and
    its resolved scenario (base file and vessel included; not their paths)."""
    h = hashlib.sha256()
    h.update(json.dumps({"mode": data.mode, "controllers": data.controllers,
                         "success": {k: b.model_dump() for k, b in data.success.items()}},
                        sort_keys=True).encode())
    for c, sc in zip(cases, scenarios):
        h.update(json.dumps([c.case_id, c.overrides, c.seed], sort_keys=True, default=str).encode())
        h.update(sc.model_dump_json(exclude={"vessel_file"}).encode())
    return h.hexdigest()[:16]


def _key_files_from(dotted: dict[str, Any], path: Path) -> None:
    """The key files (and state files) among a case's overrides, in place, made
    absolute from the campaign file's directory (shipbase.config.KEY_FILE_FIELDS);
    a key file that is not there is an OverrideError naming the field."""
    for key in KEY_FILE_FIELDS:
        given = dotted.get(key)
        if not isinstance(given, str) or not given:
            continue
        full = (path.parent / Path(given).expanduser()).resolve()
        dotted[key] = str(full)
        if key.endswith(".key_file") and not full.exists():
            shown = repr(given) if given == str(full) else f"{given!r} ({full})"
            reason = f"{shown}: key file not found" + ("" if Path(given).is_absolute() else
                                                       f" (relative paths are from {path.parent.resolve()})")
            raise OverrideError(f"{path}: {key}: {reason}", key, reason)


def load_campaign(path: str | Path) -> CampaignSpec:
    """Read and validate a campaign file and build every case's scenario
    (a wrong path or value anywhere is a :class:`CampaignError` before anything runs)."""
    path = Path(path)
    file = str(path)
    try:
        raw = _read_toml(path)
    except ConfigError as exc:
        raise CampaignError(str(exc)) from None
    try:
        data = CampaignFile.model_validate(raw)
    except ValidationError as exc:
        raise CampaignError(_format(file, exc)) from None
    labels = _check_file(data, file)
    base = (path.parent / data.scenario).resolve()
    if not base.is_file():
        raise CampaignError(f"{file}: scenario: {data.scenario!r}: file not found")
    try:  # the base alone first: its own mistakes are named as such
        load_scenario_dotted(base, {})
    except ConfigError as exc:
        raise CampaignError(f"{file}: scenario: {exc}") from None
    cases = expand_cases(data)
    common = {"duration_s": data.duration_s} if data.duration_s is not None else {}
    scenarios = []
    for case in cases:
        dotted = dict(common)
        for key, value in case.overrides.items():
            if isinstance(value, dict) and _section_model(key) is not None:
                dotted.update(flatten(value, key + "."))
            else:
                dotted[key] = value
        dotted["seed"] = case.seed
        try:
            _key_files_from(dotted, path)  # a key file the campaign names: relative to the campaign
            scenarios.append(load_scenario_dotted(base, dotted))
        except OverrideError as exc:
            raise CampaignError(_override_message(file, exc, case, labels, data)) from None
    sources = {k: kind for k, (_, kind) in labels.items()}
    return CampaignSpec(path, data, base, tuple(cases), tuple(scenarios), sources, _digest(data, cases, scenarios))
