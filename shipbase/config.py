"""Configuration: TOML files validated at load into frozen, typed objects.

Every config file (vessel, scenario) is parsed with :mod:`tomllib` and checked
by pydantic models with ``extra="forbid"``: an unknown key, a missing field or
a value out of range raises :class:`ConfigError`, whose one-line message names
the file, the dotted field and the value, e.g.::

    configs/scenarios/x.toml: controller.nftsmc.eps: 0.0: must be > 0

Units are in the field names (``_m``, ``_s``, ``_N``, ``_Nm``, ``_rad``, ...);
everything inside the program is SI and radians.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal, Mapping

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)


from shipbase.errors import ConfigError  # noqa: E402,F401  (raised by every loader here)
from shipbase.resources import scenario_path


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=False)


def _finite(v: float) -> float:
    if not math.isfinite(v):
        raise ValueError("must be finite")
    return v


Finite = Annotated[float, AfterValidator(_finite)]
Positive = Annotated[float, Field(gt=0), AfterValidator(_finite)]

# the longest run a scenario may ask for: 30 days (a longer mission is several runs);
# 1e300 s would otherwise run until memory or patience runs out
MAX_DURATION_S = 30 * 86400.0
# a control period split into more physics steps than this is a typing mistake
# (1e-300 s would hang the plant in one step)
MAX_PHYSICS_STEPS_PER_PERIOD = 10_000
NonNegative = Annotated[float, Field(ge=0), AfterValidator(_finite)]


# ---------------------------------------------------------------- vessel ----


class ActuatorLimits(_Model):
    """Saturation of the generalised forces (both actuator models)."""

    tau_u_min_N: Annotated[float, Field(le=0), AfterValidator(_finite)]
    tau_u_max_N: Positive
    tau_r_max_Nm: Positive


class PropellerRudder(_Model):
    """Propeller and rudder actuator model (not in the paper: assumptions)."""

    thrust_time_constant_s: Positive
    rudder_max_deg: Annotated[float, Field(gt=0, lt=90)]
    rudder_rate_max_deg_s: Positive
    n_delta_Ns2_rad: Positive
    allocation_min_speed_m_s: Positive
    # Shaft speed reported by the emulated propulsion node (CAN feedback), from
    # T = K_T rho n^2 D^4 (assumed: a 1.2 m fixed-pitch propeller, K_T = 0.3,
    # sea water 1025 kg/m^3; 3e5 N is then 1300 rpm).
    propeller_diameter_m: Positive = 1.2
    propeller_kt: Positive = 0.3

    @property
    def rudder_max_rad(self) -> float:
        return math.radians(self.rudder_max_deg)

    @property
    def rudder_rate_max_rad_s(self) -> float:
        return math.radians(self.rudder_rate_max_deg_s)


class VesselConfig(_Model):
    """The 3-DOF model of the paper's eq. 2 plus the limits of its actuators."""

    name: str
    source: str = ""
    m11_kg: Positive
    m22_kg: Positive
    m33_kg_m2: Positive
    d11_kg_s: Positive
    d22_kg_s: Positive
    d33_kg_m2_s: Positive
    length_m: Positive
    beam_m: Positive
    limits: ActuatorLimits
    propeller_rudder: PropellerRudder


# -------------------------------------------------------------- scenario ----


class InitialState(_Model):
    x_m: Finite = 0.0
    y_m: Finite = 0.0
    psi_rad: Finite = 0.0
    u_m_s: Finite = 0.0
    v_m_s: Finite = 0.0
    r_rad_s: Finite = 0.0

    def as_tuple(self) -> tuple[float, float, float, float, float, float]:
        return (self.x_m, self.y_m, self.psi_rad, self.u_m_s, self.v_m_s, self.r_rad_s)


class PaperDisturbance(_Model):
    """The paper's sinusoidal disturbance, section 4, with its amplitudes:

    tau_wu = surge_N (sin 0.2t + cos 0.5t), tau_wv = sway_N (sin 0.1t + cos 0.4t),
    tau_wr = yaw_Nm (sin 0.5t + cos 0.3t).
    """

    surge_N: NonNegative = 0.0
    sway_N: NonNegative = 0.0
    yaw_Nm: NonNegative = 0.0


class Current(_Model):
    """Irrotational (spatially uniform) ocean current in the earth frame."""

    speed_m_s: NonNegative = 0.0
    direction_rad: Finite = 0.0
    variation_amplitude_m_s: NonNegative = 0.0
    variation_period_s: Positive = 600.0


class GaussMarkov(_Model):
    """First-order Gauss-Markov force disturbance, stationary standard deviations."""

    time_constant_s: Positive = 30.0
    sigma_surge_N: NonNegative = 0.0
    sigma_sway_N: NonNegative = 0.0
    sigma_yaw_Nm: NonNegative = 0.0


class Environment(_Model):
    paper_disturbance: PaperDisturbance = PaperDisturbance()
    current: Current = Current()
    gauss_markov: GaussMarkov = GaussMarkov()


class VirtualControl(_Model):
    """Eq. 5: alpha = R(psi)^T (p_d' - k e / W), W = sqrt(|e|^2 + C).

    The robust variant adds ``- k_far e / sqrt(|e|^2 + C_far)``: up to
    ``k_far`` more closing speed far from the path (the paper's k alone closes
    at most at k = 1 m/s, minutes for a ship that starts hundreds of metres
    behind), little near it.
    """

    k_m_s: Positive = 1.0
    C_m2: Positive = 5.0
    k_far_m_s: NonNegative = 2.0
    C_far_m2: Positive = 400.0


class DisturbanceBounds(_Model):
    """Assumption 2's known bounds tau*_w, used in the switching gains.

    The paper also states tau*_wv = 1e3 N but its gains zeta1..4 use only the
    surge and yaw bounds; so do ours (docs/controller.md).
    """

    tau_wu_N: NonNegative = 1e5
    tau_wr_Nm: NonNegative = 1e3


class NftsmcGains(_Model):
    """NFTSMC surfaces (eqs. 15-16) and reaching law (17-18).

    Defaults are the ones that work at 50 Hz (see configs and docs/controller.md):
    mu = 1 /s keeps mu*Ts = 0.02 at 50 Hz (the paper's mu = 1000 needs > 500 Hz);
    the sway/yaw surface has its own a_v = b_v = 0.1 (the paper's single a = b = 1
    puts the heading into a saturated limit cycle on the curve).
    ``k1``/``k2`` = "c1" picks Yang and Yang's values that make beta C1 at eps.
    """

    a: Positive = 1.0
    b: Positive = 1.0
    a_v: Positive = 0.1
    b_v: Positive = 0.1
    q: Annotated[int, Field(gt=0)] = 21
    p: Annotated[int, Field(gt=0)] = 27
    eps: Positive = 0.9
    k1: float | Literal["c1"] = "c1"
    k2: float | Literal["c1"] = "c1"
    eta1: Positive = 1e-3
    eta2: Positive = 1e-3
    eta3: Positive = 1e-3
    eta4: Positive = 1e-3
    mu: Positive = 1.0
    # robust variant: the sway/yaw surface's own reaching rate (a steering
    # gear's rate limit cannot follow mu = 1: docs/controller.md)
    mu_v: Positive = 0.5

    @model_validator(mode="after")
    def _check(self) -> "NftsmcGains":
        if not 0.0 < self.q / self.p < 1.0:
            raise _FieldError("q", self.q, f"q/p = {self.q}/{self.p} must be in (0, 1)")
        if (self.k1 == "c1") != (self.k2 == "c1"):
            raise _FieldError("k1", self.k1, 'k1 and k2 must both be numbers or both "c1"')
        for name in ("k1", "k2"):
            v = getattr(self, name)
            if v != "c1" and not math.isfinite(v):
                raise _FieldError(name, v, "must be finite")
        return self

    @property
    def gamma(self) -> float:
        return self.q / self.p

    def k1_k2(self) -> tuple[float, float]:
        """(k1, k2): explicit values, or the C1-continuous ones of Yang and Yang."""
        if self.k1 == "c1":
            g, e = self.gamma, self.eps
            return (2.0 - g) * e ** (g - 1.0), (g - 1.0) * e ** (g - 2.0)
        return float(self.k1), float(self.k2)


class SmcGains(_Model):
    """Conventional SMC (section 4): linear surface, sign reaching law.

    ``lam`` plays the role of NFTSMC's ``a`` and is equal to it by default;
    ``eta_*`` and ``mu`` likewise (same tuning procedure, see docs/controller.md).
    """

    lam: Positive = 1.0
    lam_v: Positive = 0.1
    eta_u: Positive = 1e-3
    eta_r: Positive = 1e-3
    mu: NonNegative = 1.0
    mu_v: NonNegative = 0.5  # robust variant: the yaw surface's own rate (as NFTSMC's)
    surge_integral: bool = True


class ObserverConfig(_Model):
    """The disturbance observer (autopilot/observer.py): gains L per channel.

    The discrete observer's pole is 1 - L Ts: L Ts must stay below 1 at the
    control rate (2 is its stability limit; checked with the scenario).
    ``residual_*`` bound the estimation error d - d_hat: with the observer on,
    the switching gains cover this instead of the whole disturbance
    (``disturbance_bounds``), the same procedure for NFTSMC and SMC.
    """

    bandwidth_u_rad_s: Positive = 5.0
    bandwidth_v_rad_s: Positive = 1.0
    bandwidth_r_rad_s: Positive = 1.0
    rate_time_constant_s: Positive = 0.2  # low-pass on the surge and yaw loads' rate of change
    current_gain_per_s: Positive = 0.2  # the earth-frame current fitted to the sway load
    # whose load estimate the laws use: the navigation EKF's when it runs (it
    # carries the loads and the current as states, without differencing the
    # velocities), this observer's otherwise ("auto"); or always one of them
    source: Literal["auto", "observer", "filter"] = "auto"
    residual_surge_N: NonNegative = 1e4
    residual_yaw_Nm: NonNegative = 1e3


class TurnFirstConfig(_Model):
    """Turn first (autopilot/guidance.py): a bow more than ``enter_rad`` off
    the virtual control's velocity turns toward it before tracking resumes
    within ``exit_rad``."""

    enter_rad: Annotated[float, Field(gt=0, le=math.pi)] = 1.05
    exit_rad: Annotated[float, Field(gt=0, le=math.pi)] = 0.4
    yaw_rate_rad_s: Positive = 0.3
    speed_min_m_s: Positive = 3.0
    speed_max_m_s: Positive = 10.0
    gain_r_per_s: Positive = 0.5
    gain_u_per_s: Positive = 0.3

    @model_validator(mode="after")
    def _check(self) -> "TurnFirstConfig":
        if self.exit_rad >= self.enter_rad:
            raise _FieldError("exit_rad", self.exit_rad, f"must be below enter_rad ({self.enter_rad:g})")
        if self.speed_min_m_s > self.speed_max_m_s:
            raise _FieldError("speed_min_m_s", self.speed_min_m_s, f"must not exceed speed_max_m_s ({self.speed_max_m_s:g})")
        return self


class MonitorConfig(_Model):
    """Tracking alarms: an error outside the band that grows by more than
    ``growth_m`` over ``growth_window_s`` raises an alarm (once, re-armed when
    it stops growing)."""

    growth_window_s: Positive = 8.0
    growth_m: Positive = 2.0


class ControllerConfig(_Model):
    """``variant``: "robust" (the default: disturbance observer, actuator-aware
    surge and yaw laws, turn first) or "paper" (the paper's structure as
    printed, with our documented departures: docs/controller.md); the
    ``observer`` and ``turn_first`` sections apply to "robust" only."""

    kind: Literal["nftsmc", "smc"] = "nftsmc"
    variant: Literal["robust", "paper"] = "robust"
    virtual: VirtualControl = VirtualControl()
    disturbance_bounds: DisturbanceBounds = DisturbanceBounds()
    yaw_guard_speed_m_s: Positive = 0.5
    # robust variant: sat(S2/phi) for sgn(S2) in the yaw law of both controllers
    # (a rudder cannot follow a sign that flips every step); 0 = the sign
    yaw_boundary_layer_m_s2: NonNegative = 0.01
    # robust variant with a rudder: the rudder demand through a first-order
    # filter of this time constant (s; 0 = none)
    rudder_filter_s: NonNegative = 0.0
    nftsmc: NftsmcGains = NftsmcGains()
    smc: SmcGains = SmcGains()
    observer: ObserverConfig = ObserverConfig()
    turn_first: TurnFirstConfig = TurnFirstConfig()
    monitor: MonitorConfig = MonitorConfig()


# ------------------------------------------- the emulated vessel's profile ----
# (plant_emulator/vessel_profiles.py; the autopilot's own keys live elsewhere)

#: Rover's mode numbers (ArduPilot Rover/mode.h, Mode::Number) the emulator
#: can be put in; the others (LOITER 5, AUTO 10, RTL 11, GUIDED 15, ...) need
#: navigation it does not emulate and are refused.
ROVER_START_MODES = ("MANUAL", "ACRO", "STEERING", "HOLD")


def _override_time(v: float) -> float:
    if v != -1.0 and v < 0.0:
        raise ValueError("must be -1 (never lapse), 0 (overrides disabled) or > 0")
    return v


class RoverConfig(_Model):
    """``[hil.rover]``: the ``ardupilot-rover`` vessel profile's parameters,
    named after ArduPilot Rover's (the emulator's parameter list shows them
    under those names). Defaults are Rover's own: SYSID_MYGCS 255,
    RC_OVERRIDE_TIME 3 s, FS_GCS_ENABLE 0, FS_GCS_TIMEOUT 5 s; the stream
    rates (Hz) are the SRn_ defaults of Rover/GCS_Mavlink.cpp
    (GCS_MAVLINK_Parameters::var_info: 1 Hz each; in 4.7+ the same values
    come from libraries/GCS_MAVLink/GCS_MAVLink_Parameters.cpp, MAVn_*). Two
    departures: the boat starts disarmed in HOLD (Rover's INITIAL_MODE is
    MANUAL; a human arms a boat and picks its mode), and HIGHRES_IMU, which
    Rover streams in no group, is sent only when asked for."""

    sysid_mygcs: Annotated[int, Field(ge=1, le=255)] = 255
    rc_override_time_s: Annotated[float, AfterValidator(_finite), AfterValidator(_override_time)] = 3.0
    fs_gcs_enable: Annotated[int, Field(ge=0, le=2)] = 0
    fs_gcs_timeout_s: Positive = 5.0
    start_armed: bool = False
    start_mode: Literal["MANUAL", "ACRO", "STEERING", "HOLD"] = "HOLD"
    sr_ext_stat_hz: Annotated[float, Field(ge=0, le=50)] = 1.0  # SYS_STATUS, GPS_RAW_INT
    sr_position_hz: Annotated[float, Field(ge=0, le=50)] = 1.0  # GLOBAL_POSITION_INT, LOCAL_POSITION_NED
    sr_extra1_hz: Annotated[float, Field(ge=0, le=50)] = 1.0  # ATTITUDE
    sr_extra2_hz: Annotated[float, Field(ge=0, le=50)] = 1.0  # VFR_HUD
    sr_extra3_hz: Annotated[float, Field(ge=0, le=50)] = 1.0  # SYSTEM_TIME


class SigningConfig(_Model):
    """``[hil.signing]``: MAVLink 2 message signing (drivers/signing.py), on when
    ``key_file`` is set (or ``--signing-key``): the 32-byte secret, raw, 64 hex
    digits or base64, in a file readable by its owner only (relative paths from
    the scenario file's directory). ``link_id``: our link id in every signature.
    ``state_file``: where the timestamps persist across restarts (default:
    beside the key, ``KEY.autopilot.state`` / ``KEY.vessel.state``)."""

    key_file: str = ""  # "" : no signing
    link_id: Annotated[int, Field(ge=0, le=255)] = 0
    state_file: str = ""  # "" : beside the key


class VesselProfileKeys(_Model):
    """Mixed into :class:`HilConfig`: which vessel the emulator plays on the
    wire (``hil.vessel_profile``) and the rover profile's ``[hil.rover]``."""

    vessel_profile: Literal["hil", "ardupilot-rover"] = "hil"
    rover: RoverConfig = RoverConfig()



class ImpairConfig(_Model):
    """``[hil.impair]``: a seeded impairment stage on the link between the two
    processes (drivers/impair.py; README "Impairment"). ``spec`` is the string
    ``shiphil run --impair`` takes (which replaces this table); ``direction``
    and ``seed`` are defaults its ``dir=`` and ``seed=`` items replace."""

    spec: str = ""
    direction: Literal["both", "up", "down"] = "both"
    seed: Annotated[int, Field(ge=0)] = 0

    @field_validator("spec")
    @classmethod
    def _spec_parses(cls, v: str) -> str:
        from shipbase.impair_spec import ImpairSpecError, parse_spec

        try:
            parse_spec(v, where="hil.impair.spec")
        except ImpairSpecError as exc:
            raise _PrefixedError(str(exc)) from None
        return v

    def resolved(self):
        """The shipbase.impair_spec.ImpairSpec this table asks for."""
        from shipbase.impair_spec import parse_spec

        return parse_spec(self.spec, direction=self.direction, seed=self.seed)


def parse_endpoint(text: str) -> tuple[str, int]:
    """ "A.B.C.D:PORT" -> (address, port), as a UDP socket names its peers."""
    import ipaddress

    host, sep, port = text.rpartition(":")
    try:
        if not sep:
            raise ValueError
        addr = str(ipaddress.IPv4Address(host))
        num = int(port)
    except ValueError:
        raise _PrefixedError(f"hil.vessel_endpoint: {text!r}: not an endpoint A.B.C.D:PORT "
                             "(an IPv4 address and a port)") from None
    if not 1 <= num <= 65535:
        raise _PrefixedError(f"hil.vessel_endpoint: {text!r}: port {num} out of 1..65535")
    return addr, num


class HilConfig(VesselProfileKeys):
    """The bridge: what the vessel (emulated or real) and the autopilot agree on.

    The local frame's origin (the paper's O_n) is ``origin`` = "config" (the
    lat/lon below; the emulator puts the ship's initial x, y relative to it) or
    "first_fix" (the autopilot takes the first valid fix as its origin).
    """

    origin: Literal["config", "first_fix"] = "config"
    # Jimei University, Xiamen (the paper's authors' harbour), WGS-84.
    origin_lat_deg: Annotated[float, Field(ge=-90, le=90)] = 24.5880
    origin_lon_deg: Annotated[float, Field(ge=-180, le=180)] = 118.0970
    origin_alt_m: Finite = 0.0
    sensors: Literal["none", "rtk-ins", "standalone-gnss"] = "rtk-ins"
    command_profile: Literal["hil", "ardupilot"] = "hil"
    # where thrust and rudder commands go: MAVLink (command_profile) or the
    # CAN bus of the [can] section; state always comes over MAVLink
    command_link: Literal["mavlink", "can"] = "mavlink"
    vessel_system_id: Annotated[int, Field(ge=1, le=255)] = 1
    vessel_component_id: Annotated[int, Field(ge=1, le=255)] = 1
    autopilot_system_id: Annotated[int, Field(ge=1, le=255)] = 245
    autopilot_component_id: Annotated[int, Field(ge=1, le=255)] = 191
    gnss_rate_hz: Positive = 10.0
    ins_rate_hz: Positive = 50.0
    watchdog_s: Positive = 1.0
    stale_s: Positive = 0.5
    position_gate_m: Positive = 20.0
    jump_confirm_s: Positive = 2.0  # a jumped position is believed after agreeing this long
    # autopilot state filter: "ekf" (autopilot/navfilter.py, the model-based
    # Kalman filter, noise from the `sensors` profile), "complementary"
    # (autopilot/estimator.py), "none" (the INS output as it comes), or "auto":
    # the EKF unless `sensors` is "none" (noise-free state needs no filter)
    state_filter: Literal["auto", "none", "complementary", "ekf"] = "auto"
    # the EKF's tuning, by autopilot.navfilter.NavTuning field name
    navfilter: dict[str, float] = {}
    filter_position_tc_s: Positive = 5.0
    filter_velocity_tc_s: Positive = 0.3
    connect_timeout_s: Positive = 10.0
    lockstep_timeout_s: Positive = 5.0
    # realtime runs the wall clock times this: at 1e-3 a 50 Hz step is 20 s of wall time,
    # at 1e3 it is 20 us, below what two processes over UDP hand over
    speed_factor: Annotated[float, Field(ge=1e-3, le=1e3), AfterValidator(_finite)] = 1.0

    # ---- the vessel link, autopilot side: what the autopilot asks of a real
    # vessel and checks on it (README "Driving an ArduPilot boat").
    # Position and velocity from LOCAL_POSITION_NED ("local": the vessel's local
    # frame, whose origin is its EKF origin, offset once against the fix) or
    # GLOBAL_POSITION_INT ("global": WGS-84 lat/lon around origin_lat/lon_deg,
    # velocity in cm/s).
    position_source: Literal["local", "global"] = "local"
    # realtime only (never in lockstep): ask the vessel for the position and
    # attitude messages at ins_rate_hz and GPS_RAW_INT at gnss_rate_hz
    # (MAV_CMD_SET_MESSAGE_INTERVAL, else REQUEST_DATA_STREAM), and alarm on a
    # stream slower than 70 % of that
    request_streams: bool = True
    # no vessel HEARTBEAT for this long: its armed state and mode are unknown, neutral command
    heartbeat_timeout_s: Positive = 3.0
    # the vessel's UDP endpoint "A.B.C.D:PORT", when it is known (a radio modem's or a
    # router's address): the source lock is pinned to it from the start, nothing claiming
    # the vessel from elsewhere is ever taken, and it never re-binds. "" (the default):
    # the endpoint of the vessel's first valid HEARTBEAT (README "Signing and source lock")
    vessel_endpoint: str = ""
    # MAVLink 2 signing, both ways (README "Signing and source lock")
    signing: SigningConfig = SigningConfig()
    # mission time (README "Mission clock and restarts"): the vessel's time_usec of mission
    # t = 0, to resume a mission after an autopilot restart (None: the first sample's);
    # negative after a vessel reboot mid-mission (its clock restarted, the mission went on).
    # Not dumped (a campaign's case files start their vessel afresh; TOML has no None)
    mission_start_usec: Annotated[int | None, Field(ge=-2**62, le=2**62, exclude=True)] = None
    # realtime: a state stamped more than this ahead of the vessel's clock (as the
    # mission clock estimates it from the least-delayed samples) is refused
    max_stamp_ahead_s: Positive = 0.1
    impair: ImpairConfig = ImpairConfig()  # the link's impairment (README "Impairment"); none by default

    @field_validator("vessel_endpoint")
    @classmethod
    def _endpoint_parses(cls, v: str) -> str:
        if v:
            parse_endpoint(v)
        return v


class CanMessages(_Model):
    """Which DBC message plays which role (a vessel's own DBC may name them otherwise)."""

    command: str = "AP_COMMAND"
    rudder_status: str = "RUDDER_STATUS"
    propulsion_status: str = "PROPULSION_STATUS"
    node_fault: str = "NODE_FAULT"


class CanSignals(_Model):
    """Which DBC signal plays which role. Values are physical (N, rad, rpm)
    after the DBC's scaling. ``stamp`` and ``checksum`` may be "" for a DBC
    without them (then lockstep takes the first command after each state
    sample, and frames carry no checksum)."""

    thrust_demand: str = "ThrustDemand"
    rudder_demand: str = "RudderDemand"
    stamp: str = "StampMs"
    mode: str = "Mode"
    alive_counter: str = "AliveCounter"
    checksum: str = "Checksum"
    rudder_angle: str = "RudderAngle"
    thrust: str = "Thrust"
    shaft_speed: str = "ShaftSpeed"
    fault: str = "Fault"
    node_id: str = "NodeId"
    fault_code: str = "FaultCode"
    source_id: str = "SourceId"


class DroneCanConfig(_Model):
    """Node ids and the command convention of the DroneCAN profile; the
    autopilot sends by it and the emulator's nodes obey only it.

    The rudder is entry ``rudder_actuator_id`` of a
    uavcan.equipment.actuator.ArrayCommand, of ``command_type`` "position"
    (rad; the default) or "unitless" (-1..1 of the vessel's rudder hard-over).
    The thrust is entry ``esc_index`` of a uavcan.equipment.esc.RawCommand
    (``thrust_via = "esc"``, the default), or (``thrust_via = "actuator"``) the
    UNITLESS entry ``thrust_actuator_id`` of the same ArrayCommand (-1 full
    astern .. 1 full ahead); ``thrust_actuator_id`` is used only then. A node ignores (counts,
    and reports at most once a second) commands for other actuator ids or of
    another type, as an ArduPilot-style servo does.

    ArduPilot's DroneCAN servo outputs (SERVOn in CAN_D1_UC_SRV_BM) send
    ``actuator_id = n`` (the servo channel index + 1), UNITLESS: for a boat
    with steering on SERVO1 and throttle on SERVO3, ``command_type =
    "unitless"``, ``rudder_actuator_id = 1``, ``thrust_via = "actuator"``,
    ``thrust_actuator_id = 3`` (a throttle on a DroneCAN ESC instead:
    ``thrust_via = "esc"`` and its ``esc_index``).
    """

    autopilot_node_id: Annotated[int, Field(ge=1, le=127)] = 10
    rudder_node_id: Annotated[int, Field(ge=1, le=127)] = 20
    esc_node_id: Annotated[int, Field(ge=1, le=127)] = 21
    esc_index: Annotated[int, Field(ge=0, le=19)] = 0
    rudder_actuator_id: Annotated[int, Field(ge=0, le=255)] = 0
    command_type: Literal["position", "unitless"] = "position"
    thrust_via: Literal["esc", "actuator"] = "esc"
    thrust_actuator_id: Annotated[int, Field(ge=0, le=255)] = 3  # ArduPilot Rover's throttle: SERVO3

    @model_validator(mode="after")
    def _check(self) -> "DroneCanConfig":
        ids = {"autopilot_node_id": self.autopilot_node_id, "rudder_node_id": self.rudder_node_id,
               "esc_node_id": self.esc_node_id}
        for name, v in ids.items():
            other = [n for n, w in ids.items() if w == v and n != name]
            if other:
                raise _FieldError(name, v, f"the same node id as {other[0]}: every node needs its own")
        if self.thrust_via == "actuator":
            if self.command_type != "unitless":
                raise _FieldError("thrust_via", self.thrust_via,
                                  'a thrust by actuator is UNITLESS (-1..1): needs command_type = "unitless"')
            if self.thrust_actuator_id == self.rudder_actuator_id:
                raise _FieldError("thrust_actuator_id", self.thrust_actuator_id, "the rudder's actuator id")
        return self


#: The ``can.options`` each interface takes: its python-can bus constructor's
#: keyword parameters (python-can 4.6: SocketcanBus, VirtualBus, SlcanBus;
#: drivers/can_local.py LocalCanBus), plus ``can_filters`` (every bus's,
#: BusABC) and ``bitrate`` (always passed: can.bitrate; ignored where the bus
#: has none, as SocketCAN's, set by ``ip link``). These constructors swallow
#: any other keyword without a word, so a misspelt option would be ignored;
#: tests/unit/test_can_secoc.py checks the table against the constructors.
#: Other interfaces (pcan, kvaser, ...) read backend keywords through
#: ``**kwargs`` that python-can does not list: their options are not checked.
CAN_INTERFACE_OPTIONS: Mapping[str, frozenset[str]] = {
    "local": frozenset({"can_filters", "bitrate", "receive_own_messages", "socket_dir", "rcvbuf"}),
    "socketcan": frozenset({"can_filters", "bitrate", "receive_own_messages", "local_loopback", "fd",
                            "ignore_rx_error_frames"}),
    "virtual": frozenset({"can_filters", "bitrate", "receive_own_messages", "rx_queue_size",
                          "preserve_timestamps", "protocol"}),
    "slcan": frozenset({"can_filters", "bitrate", "tty_baudrate", "timing", "sleep_after_open", "rtscts",
                        "listen_only", "timeout", "btr"}),
}


def check_can_options(interface: str, options: Mapping[str, Any]) -> tuple[str, str] | None:
    """(the first key ``interface`` does not take, why), or None."""
    known = CAN_INTERFACE_OPTIONS.get("local" if interface in ("local", "shiphil-local") else interface)
    if known is None:
        return None
    for key in options:
        if key not in known:
            return key, f"not an option of the {interface!r} interface (it takes {', '.join(sorted(known))})"
    return None


class SecocConfig(_Model):
    """AUTOSAR SecOC-style authentication of the command frames (off unless
    ``[can.secoc] key_file`` is set; DBC profile only). Each AP_COMMAND is followed
    by an authenticator frame (``message`` in ``dbc``, by default
    configs/can/shiphil_secoc.dbc's AP_COMMAND_AUTH 0x101) carrying the low
    ``freshness_bits`` of a 64-bit freshness value and ``mac_bits`` of
    HMAC-SHA256 over (CAN id, the command's 8 bytes, the full freshness);
    drivers/can_secoc.py. ``key_file``: 16 to 64 bytes, raw, hex or base64,
    relative to the scenario, readable by its owner only. ``state_file``: where
    the sender's and the receiver's freshness values persist across restarts
    (default: beside the key, ``KEY.secoc.state``; relative to the scenario)."""

    key_file: str = ""  # "" (the default): off
    state_file: str = ""  # "" : beside the key
    mac_bits: Literal[24, 32, 40, 48] = 48
    freshness_bits: Annotated[int, Field(ge=8, le=16)] = 16
    dbc: str = ""
    message: str = "AP_COMMAND_AUTH"
    # commands kept waiting for their authenticator (a forger's commands between ours)
    pending: Annotated[int, Field(ge=1, le=16)] = 4

    @property
    def enabled(self) -> bool:
        return bool(self.key_file)

    @model_validator(mode="after")
    def _check(self) -> "SecocConfig":
        if self.model_fields_set and "key_file" not in self.model_fields_set:
            raise _FieldError("key_file", "", 'required: [can.secoc] turns SecOC on (key_file = "" keeps it off)')
        return self


class CanConfig(_Model):
    """Thrust and rudder commands over CAN (``--link can``); state stays on MAVLink.

    ``interface``/``channel``/``bitrate``/``options`` open the python-can bus
    exactly as given (python-can's environment variables and ~/.canrc are
    ignored). "local" is shiphil's host-local bus between processes
    (drivers/can_local.py). ``dbc`` is relative to the scenario file; empty
    means the shipped configs/can/shiphil.dbc (shipbase.resources.DEFAULT_DBC).
    """

    profile: Literal["dbc", "dronecan"] = "dbc"
    interface: str = "local"
    channel: str = "shiphil"
    bitrate: Annotated[int, Field(gt=0)] = 500_000
    options: dict[str, Any] = {}
    dbc: str = ""
    messages: CanMessages = CanMessages()
    signals: CanSignals = CanSignals()
    dronecan: DroneCanConfig = DroneCanConfig()
    secoc: SecocConfig = SecocConfig()  # command authentication (off without a key_file)
    # the actuator nodes' supervision of the command stream
    command_timeout_s: Positive = 0.25  # silence beyond this: safe state
    frozen_frames: Annotated[int, Field(ge=2, le=100)] = 3  # this many frames with one alive counter: frozen
    recover_frames: Annotated[int, Field(ge=1, le=1000)] = 5  # good frames in a row to leave the safe state
    rudder_safe: Literal["amidships", "hold"] = "amidships"
    # the autopilot's supervision of the nodes' feedback
    feedback_timeout_s: Positive = 0.5

    @model_validator(mode="after")
    def _check_can(self) -> "CanConfig":
        bad = check_can_options(self.interface, self.options)
        if bad is not None:
            raise _FieldError(f"options.{bad[0]}", self.options[bad[0]], bad[1])
        if self.secoc.enabled and self.profile != "dbc":
            raise _FieldError("secoc", "[can.secoc]", f"SecOC authenticates the DBC profile's frames, not {self.profile!r}'s")
        return self


class MetricsConfig(_Model):
    convergence_band_m: Positive = 1.0


class Scenario(_Model):
    name: str
    description: str = ""
    vessel_file: str
    vessel: VesselConfig
    duration_s: Annotated[float, Field(gt=0, le=MAX_DURATION_S), AfterValidator(_finite)]
    control_rate_hz: Annotated[float, Field(ge=0.1, le=1000.0), AfterValidator(_finite)] = 50.0
    physics_step_s: Annotated[float, Field(ge=1e-5), AfterValidator(_finite)] = 0.01
    actuators: Literal["ideal", "propeller_rudder"] = "ideal"
    seed: Annotated[int, Field(ge=0)] = 0
    initial_state: InitialState = InitialState()
    trajectory: dict[str, Any]
    environment: Environment = Environment()
    controller: ControllerConfig = ControllerConfig()
    metrics: MetricsConfig = MetricsConfig()
    hil: HilConfig = HilConfig()
    can: CanConfig = CanConfig()

    @field_validator("trajectory")
    @classmethod
    def _trajectory(cls, v: dict[str, Any]) -> dict[str, Any]:
        from shipbase.trajectory import make_trajectory

        params = dict(v)
        kind = params.pop("kind", None)
        if kind is None:
            raise _FieldError("kind", None, "missing")
        try:
            make_trajectory(kind, **params)
        except ValueError as exc:  # message already names trajectory.<field>
            raise _PrefixedError(str(exc)) from None
        return v

    @property
    def control_period_s(self) -> float:
        return 1.0 / self.control_rate_hz

    def make_trajectory(self):
        from shipbase.trajectory import make_trajectory

        params = dict(self.trajectory)
        return make_trajectory(params.pop("kind"), **params)


# ----------------------------------------------------------------- loading --


class _FieldError(ValueError):
    """Raised inside a validator to name a sub-field and its value."""

    def __init__(self, field: str, value: Any, reason: str) -> None:
        super().__init__(reason)
        self.field, self.value, self.reason = field, value, reason


class _PrefixedError(ValueError):
    """A validator message that already reads 'section.field: value ...'."""


def _format_validation_error(file: str, exc: ValidationError) -> str:
    err = exc.errors(include_url=False)[0]
    loc = ".".join(str(p) for p in err["loc"])
    ctx = err.get("ctx") or {}
    inner = ctx.get("error")
    if isinstance(inner, _FieldError):
        field = f"{loc}.{inner.field}" if loc else inner.field
        return f"{file}: {field}: {inner.value!r}: {inner.reason}"
    if isinstance(inner, _PrefixedError):
        return f"{file}: {inner}"
    kind = err["type"]
    if kind == "missing":
        return f"{file}: {loc}: missing required field"
    if kind == "extra_forbidden":
        return f"{file}: {loc}: unknown field (value {err['input']!r})"
    msg = err["msg"]
    if msg.startswith("Value error, "):
        msg = msg[len("Value error, ") :]
    return f"{file}: {loc}: {err['input']!r}: {msg}"


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        with path.open("rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"{path}: file not found") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a directory, not a TOML file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: invalid TOML: {exc}") from None


def _validate(model: type[_Model], data: dict[str, Any], file: str):
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_format_validation_error(file, exc)) from None


def load_vessel(path: str | Path) -> VesselConfig:
    """Load and validate a vessel file (configs/vessels/*.toml)."""
    path = Path(path)
    return _validate(VesselConfig, _read_toml(path), str(path))


def load_scenario(path: str | Path, **overrides: Any) -> Scenario:
    """Load and validate a scenario file; its ``vessel`` path is relative to it.
    ``path`` may also name a shipped scenario (``"paper_line"``, see
    :func:`shipbase.resources.scenario_path`).

    ``overrides`` replace top-level scenario fields (``duration_s=...``) and are
    validated like the file's own values.
    """
    return load_scenario_dotted(path, {}, **overrides)


# ------------------------------------------------- dotted-path overrides ----


class OverrideError(ConfigError):
    """A scenario that does not validate (with or without dotted overrides).

    The message is the usual one line (file, field, value). ``field`` is the
    dotted location at fault as a campaign names it (``environment.current.
    speed_m_s``, ``vessel.limits.tau_u_max_N``, ``trajectory.radius_m``), or
    None when no field is to blame; ``reason`` is what follows the field in
    the message (``-0.5: Input should be greater than or equal to 0``).
    """

    def __init__(self, message: str, field: str | None, reason: str) -> None:
        super().__init__(message)
        self.field, self.reason = field, reason


def set_dotted(data: dict[str, Any], dotted: str, value: Any, file: str = "") -> None:
    """``data["a"]["b"]["c"] = value`` for ``dotted = "a.b.c"``, creating the
    tables on the way (a deep copy of ``value`` is stored)."""
    import copy

    keys = dotted.split(".")
    if any(not k for k in keys):
        raise OverrideError(f"{file}: {dotted}: empty key in a dotted path", dotted, "empty key in a dotted path")
    node = data
    for i, key in enumerate(keys[:-1]):
        nxt = node.setdefault(key, {})
        if not isinstance(nxt, dict):
            at = ".".join(keys[: i + 1])
            reason = f"{nxt!r}: is a value, not a table (cannot set {dotted})"
            raise OverrideError(f"{file}: {at}: {reason}", at, reason)
        node = nxt
    node[keys[-1]] = copy.deepcopy(value)


def _validate_at(model: type[_Model], data: dict[str, Any], file: str, prefix: str = ""):
    """:func:`_validate`, raising :class:`OverrideError` with the field at fault."""
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        msg = _format_validation_error(file, exc)
        err = exc.errors(include_url=False)[0]
        field = ".".join(str(p) for p in err["loc"])
        inner = (err.get("ctx") or {}).get("error")
        if isinstance(inner, _FieldError):
            field = f"{field}.{inner.field}" if field else inner.field
        elif isinstance(inner, _PrefixedError):  # "trajectory.radius_m: ..."
            field = str(inner).split(":", 1)[0]
        rest = msg[len(file) + 2 :]
        reason = rest[len(field) + 2 :] if rest.startswith(field + ": ") else rest
        raise OverrideError(msg, prefix + field if field else None, reason) from None


def rudder_turning_problem(vessel) -> str | None:
    """Why the rudder cannot turn the ship at all, or None: at full speed
    (thrust limit over surge damping) its steady yaw rate must reach
    0.005 rad/s (a turning circle under 2.8 km at 14 m/s)."""
    pr = vessel.propeller_rudder
    u_max = vessel.limits.tau_u_max_N / vessel.d11_kg_s
    r_max = pr.n_delta_Ns2_rad * u_max * u_max * pr.rudder_max_rad / vessel.d33_kg_m2_s
    if r_max < 0.005:
        return (
            f"the rudder cannot turn the ship: at full speed ({u_max:.1f} m/s) it holds a yaw rate of "
            f"{r_max:.2g} rad/s at most (turning circle {u_max / max(r_max, 1e-300):.3g} m); "
            f"n_delta_Ns2_rad or rudder_max_deg is far too small"
        )
    return None


def _check_cross_fields(scenario: Scenario, path: Path) -> None:
    """The rules that join fields: the observer gains against the control
    rate, the navigation filter's tuning against the vessel and the rate."""
    Ts = scenario.control_period_s
    obs = scenario.controller.observer
    for ch in ("u", "v", "r"):
        L = getattr(obs, f"bandwidth_{ch}_rad_s")
        if L * Ts >= 1.0:
            field = f"controller.observer.bandwidth_{ch}_rad_s"
            reason = (f"{L!r}: L Ts = {L * Ts:.3g} at {scenario.control_rate_hz:g} Hz; "
                      f"the discrete observer needs L Ts < 1 (unstable at 2)")
            raise OverrideError(f"{path}: {field}: {reason}", field, reason)
    if scenario.controller.observer.source == "filter" and scenario.hil.state_filter not in ("auto", "ekf"):
        field = "controller.observer.source"
        reason = f"'filter': the loads come from the navigation EKF, but hil.state_filter is {scenario.hil.state_filter!r}"
        raise OverrideError(f"{path}: {field}: {reason}", field, reason)
    if scenario.actuators == "propeller_rudder":
        why = rudder_turning_problem(scenario.vessel)
        if why is not None:
            field = "vessel.propeller_rudder.n_delta_Ns2_rad"
            raise OverrideError(f"{path}: {field}: {scenario.vessel.propeller_rudder.n_delta_Ns2_rad!r}: {why}",
                                field, why)
    if scenario.hil.navfilter or scenario.hil.state_filter == "ekf":
        from shipbase.navtuning import NavNoise, check_filter_step, make_tuning
        from shipbase.sensor_profiles import get_profile

        v = scenario.vessel
        try:
            NavNoise.from_profile(get_profile(scenario.hil.sensors))
            make_tuning(**scenario.hil.navfilter)
            check_filter_step(v.m11_kg, v.m22_kg, v.m33_kg_m2, v.d11_kg_s, v.d22_kg_s, v.d33_kg_m2_s, Ts)
        except (ValueError, TypeError) as exc:
            msg = str(exc)
            field, _, reason = msg.partition(": ")
            field = "hil.navfilter." + field[len("filter."):] if field.startswith("filter.") else "hil.navfilter"
            raise OverrideError(f"{path}: {field}: {reason or msg}", field, reason or msg) from None


#: the scenario's file paths of secrets and their state, each relative to the file
#: that names it (README "Signing and source lock", "CAN authentication")
KEY_FILE_FIELDS = ("hil.signing.key_file", "hil.signing.state_file", "can.secoc.key_file", "can.secoc.state_file")


def resolve_key_files(data: dict, path: Path, fields: tuple[str, ...] = KEY_FILE_FIELDS) -> None:
    """``data``'s key files (and their state files), in place, made absolute from
    ``path``'s directory, as a user reads a config file (the processes, a
    campaign's workers, run from other directories)."""
    for dotted in fields:
        *parents, leaf = dotted.split(".")
        table = data
        for part in parents:
            table = table.get(part) if isinstance(table, dict) else None
        if isinstance(table, dict) and isinstance(table.get(leaf), str) and table[leaf]:
            table[leaf] = str((path.parent / Path(table[leaf]).expanduser()).resolve())


def check_key_files(scenario: "Scenario", path: str | Path, given: Mapping[str, str] | None = None) -> None:
    """A key file the scenario names that is not there: one line naming the
    config file ``path``, the field and the file (``given``: the text as
    written, by field)."""
    for dotted, value in (("hil.signing.key_file", scenario.hil.signing.key_file),
                          ("can.secoc.key_file", scenario.can.secoc.key_file)):
        if value and not Path(value).exists():
            text = (given or {}).get(dotted, value)
            shown = repr(text) if text == value else f"{text!r} ({value})"
            reason = f"{shown}: key file not found" + ("" if Path(text).is_absolute() else
                                                       f" (relative paths are from {Path(path).resolve().parent})")
            raise OverrideError(f"{path}: {dotted}: {reason}", dotted, reason)


def _given(data: dict, fields: tuple[str, ...] = KEY_FILE_FIELDS) -> dict[str, str]:
    out = {}
    for dotted in fields:
        v: Any = data
        for part in dotted.split("."):
            v = v.get(part) if isinstance(v, dict) else None
        if isinstance(v, str):
            out[dotted] = v
    return out


def load_scenario_dotted(path: str | Path, dotted: Mapping[str, Any], **overrides: Any) -> Scenario:
    """:func:`load_scenario` with nested overrides applied to the file's data
    before validation: ``{"environment.current.speed_m_s": 0.5,
    "trajectory.radius_m": 150.0, "vessel.limits.tau_u_max_N": 6e5}``.

    Keys are dotted paths into the scenario; ``vessel.*`` goes into the vessel
    file's data (``vessel`` itself replaces the vessel file, relative to the
    scenario). A value that is a table replaces the table at its path whole.
    Errors are :class:`OverrideError` (a :class:`ConfigError`) naming the field.
    """
    path = scenario_path(path)
    data = _read_toml(path)
    vessel_dotted = {}
    for key, value in dotted.items():
        if key.startswith("vessel."):
            vessel_dotted[key[len("vessel.") :]] = value
        else:
            set_dotted(data, key, value, str(path))
    vessel_ref = data.pop("vessel", None)
    if not isinstance(vessel_ref, str):
        raise OverrideError(f"{path}: vessel: {vessel_ref!r}: missing or not a file path", "vessel",
                            f"{vessel_ref!r}: missing or not a file path")
    vessel_path = (path.parent / vessel_ref).resolve()
    if not vessel_path.exists():
        raise OverrideError(f"{path}: vessel: {vessel_ref!r}: file not found", "vessel", f"{vessel_ref!r}: file not found")
    vessel_data = _read_toml(vessel_path)
    for key, value in vessel_dotted.items():
        set_dotted(vessel_data, key, value, str(vessel_path))
    data["vessel"] = _validate_at(VesselConfig, vessel_data, str(vessel_path), prefix="vessel.")
    data["vessel_file"] = str(vessel_path)
    can = data.get("can")
    if isinstance(can, dict) and isinstance(can.get("dbc"), str) and can["dbc"]:
        can["dbc"] = str((path.parent / can["dbc"]).resolve())
    given = _given(data)
    resolve_key_files(data, path, KEY_FILE_FIELDS + ("can.secoc.dbc",))  # relative to the scenario, as can.dbc
    data.update({k: v for k, v in overrides.items() if v is not None})
    scenario = _validate_at(Scenario, data, str(path))
    check_key_files(scenario, path, given)
    if scenario.duration_s < scenario.control_period_s:
        reason = (f"{scenario.duration_s!r}: shorter than one control period "
                  f"({scenario.control_period_s:g} s at {scenario.control_rate_hz:g} Hz)")
        raise OverrideError(f"{path}: duration_s: {reason}", "duration_s", reason)
    steps = scenario.control_period_s / scenario.physics_step_s
    if steps > MAX_PHYSICS_STEPS_PER_PERIOD:
        reason = (f"{scenario.physics_step_s!r}: {steps:.3g} physics steps per control period "
                  f"({scenario.control_period_s:g} s); at most {MAX_PHYSICS_STEPS_PER_PERIOD}")
        raise OverrideError(f"{path}: physics_step_s: {reason}", "physics_step_s", reason)
    if abs(steps - round(steps)) > 1e-9 * max(1.0, steps) or round(steps) < 1:
        reason = (f"{scenario.physics_step_s!r}: must divide the control period "
                  f"{scenario.control_period_s:g} s into a whole number of steps")
        raise OverrideError(f"{path}: physics_step_s: {reason}", "physics_step_s", reason)
    _check_cross_fields(scenario, path)
    return scenario


# ------------------------------------------------- run-time rules ----------


def apply_cli_overrides(scenario: Scenario, **hil: Any) -> Scenario:
    """The processes' command-line flags that replace ``hil.*`` fields
    (``command_profile``, ``state_filter``, ``command_link``, ``sensors``);
    None leaves a field as the file has it. The one place both processes
    and the CLI apply them."""
    upd = {k: v for k, v in hil.items() if v is not None}
    if not upd:
        return scenario
    return scenario.model_copy(update={"hil": scenario.hil.model_copy(update=upd)})


def check_mode(scenario: Scenario, mode: str, path: str | Path) -> None:
    """The rules that join a scenario to a clock mode: in lockstep every INS
    sample is one control step, so the INS rate must equal the control rate."""
    if mode == "lockstep" and abs(scenario.hil.ins_rate_hz - scenario.control_rate_hz) > 1e-9:
        reason = f"{scenario.hil.ins_rate_hz!r}: must equal control_rate_hz in lockstep"
        raise OverrideError(f"{path}: hil.ins_rate_hz: {reason}", "hil.ins_rate_hz", reason)


def command_limits(scenario: Scenario) -> tuple[tuple[float, float], tuple[float, float]]:
    """The thrust (N) and steer limits both ends of a link normalise commands
    by: the yaw moment (N m) with ideal actuators, the rudder angle (rad) with
    a propeller and rudder."""
    v = scenario.vessel
    lim = v.limits
    thrust = (lim.tau_u_min_N, lim.tau_u_max_N)
    if scenario.actuators == "propeller_rudder":
        rm = v.propeller_rudder.rudder_max_rad
        return thrust, (-rm, rm)
    return thrust, (-lim.tau_r_max_Nm, lim.tau_r_max_Nm)
