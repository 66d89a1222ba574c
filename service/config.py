"""The controller's settings: one object, built once at start-up and passed in.

Sources, later ones winning: defaults, the TOML file of ``serve --config``, environment variables
``ICNN_MPC_<KEY>`` with ``__`` between nested keys (``ICNN_MPC_MQTT__HOST=mosquitto``,
``ICNN_MPC_STORE__PATH=/data/store.sqlite``). Lists (``rooms``) come from the file only.

Secrets never come from the TOML file and never appear in logs or status: the API token from
``ICNN_MPC_API_TOKEN`` or a file named by ``ICNN_MPC_API_TOKEN_FILE`` (a Docker or compose
secret), the broker password likewise from ``ICNN_MPC_MQTT_PASSWORD`` or
``ICNN_MPC_MQTT_PASSWORD_FILE``. A file that names them is refused.

A wrong setting stops start-up with one line that names it (:class:`models.errors.ConfigError`);
the line never holds a secret (:mod:`service.redact`), whichever setting is wrong.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, SecretStr, ValidationError, model_validator
from pydantic_settings import BaseSettings, PydanticBaseSettingsSource, SettingsConfigDict

from models.control.comfort import DEFAULT_PLANNING_MARGIN_K, ComfortBand
from models.control.horizon import parse_steps
from models.control.mpc import MPCSettings
from models.control.offset import OffsetCorrection
from models.control.pulse import PULSE_PERIODS_S
from models.control.shortfall import DEFAULT_MEMORY_S
from models.control.solvers import DEFAULT_SOLVER, SOLVERS
from models.control.watchdog import DEFAULT_BUDGET_KH, ComfortWatchdog
from models.errors import ConfigError
from models.files import read_bounded
from models.room.changeover import parse_month_day
from models.room.valve import DEFAULT_PWM_PERIOD_S
from models.signals import SENSOR_NAMES
from models.timebase import BASE_PERIOD_S
from service.inputs import STALE_AFTER_INTERVALS
from service.redact import ENV_PREFIX, read_secret_file, redact, secrets_from_environment
from service.topics import Topics

SECRET_KEYS = ("api_token", "mqtt_password", "password", "token")
#: tokens an example or a tutorial would use; refused so that no site runs with one
PLACEHOLDER_TOKENS = frozenset({"changeme", "change-me", "secret", "token", "password", "example"})
MIN_TOKEN_LENGTH = 16
#: the configuration file is read up to this size (a TOML of 10,000 rooms is about 2 MB)
MAX_CONFIG_BYTES = 8 * 1024 * 1024
Name = Annotated[str, Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")]


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class MqttSettings(_Section):
    """The broker connection. The password is a secret (see the module docstring)."""

    host: str = "127.0.0.1"
    port: int = Field(1883, ge=1, le=65535)
    username: str | None = None
    tls: bool = False
    ca_file: Path | None = None
    certfile: Path | None = None
    keyfile: Path | None = None
    client_id: str | None = None
    keepalive_s: int = Field(30, ge=5, le=3600)
    reconnect_min_s: float = Field(1.0, gt=0, le=60)
    reconnect_max_s: float = Field(30.0, gt=0, le=600)
    availability_topic: str | None = None


class ApiSettings(_Section):
    """The REST API's address and its guards (docs/api-security.md)."""

    host: str = "127.0.0.1"
    port: int = Field(8080, ge=0, le=65535)
    #: failed token checks per client address and minute before a wrong token gets 429
    max_auth_failures_per_minute: int = Field(10, ge=1, le=10000)
    #: reverse proxies whose X-Forwarded-For names the client (IP addresses or networks in CIDR
    #: notation); from any other peer the header is ignored. None by default: the client is
    #: the TCP peer
    trusted_proxies: list[str] = Field(default_factory=list, max_length=64)

    @model_validator(mode="after")
    def _proxies_are_addresses(self) -> ApiSettings:
        import ipaddress

        for entry in self.trusted_proxies:
            try:
                network = (ipaddress.ip_network(entry, strict=True) if "/" in entry
                           else ipaddress.ip_address(entry))
            except ValueError:
                raise ValueError(f"trusted_proxies: {entry[:64]!r} is not an IP address or a "
                                 "network in CIDR notation (e.g. 172.18.0.0/16)") from None
            if isinstance(network, ipaddress.IPv4Network | ipaddress.IPv6Network) \
                    and network.prefixlen == 0:
                raise ValueError(f"trusted_proxies: {entry!r} would trust every address")
        return self


class StoreSettings(_Section):
    path: Path = Path("icnn-mpc-store.sqlite")
    retention_days: float = Field(400.0, gt=0, le=36500)
    #: how long a write waits for a lock held by another process, s
    busy_timeout_s: float = Field(2.0, gt=0, le=60)
    #: SQLite's page limit of the file (4 KiB pages); for tests that simulate a full disk
    max_page_count: int | None = Field(None, ge=1)


class ComfortSettings(_Section):
    """The comfort band of a room; the time zone is the site's."""

    lower_c: float = 22.0
    upper_day_c: float = 25.0
    upper_night_c: float = 23.0
    day_start_h: float = Field(6.0, ge=0, le=24)
    day_end_h: float = Field(22.0, ge=0, le=24)


class ThermostatSettings(_Section):
    open_margin_k: float = Field(0.5, ge=0, le=5)
    hysteresis_k: float = Field(0.5, ge=0, le=5)


class ChangeoverSettings(_Section):
    """The ambient running-mean rule, used where the gateway publishes no supply mode."""

    cooling_above_c: float = 15.0
    heating_below_c: float = 12.0
    time_constant_h: float = Field(24.0, gt=0, le=1000)
    #: the cooling season of the calendar (MM-DD, inclusive, local date): what decides until
    #: the running mean has run for one time constant, and while it stays between the two
    #: thresholds
    cooling_season_start: str = "05-01"
    cooling_season_end: str = "09-30"

    @model_validator(mode="after")
    def _dates(self) -> ChangeoverSettings:
        for key in ("cooling_season_start", "cooling_season_end"):
            try:
                parse_month_day(key, getattr(self, key))
            except ConfigError as exc:
                raise ValueError(str(exc)) from None
        return self

    def season(self) -> tuple[tuple[int, int], tuple[int, int]]:
        """(first, last) (month, day) of the cooling season."""
        return (parse_month_day("cooling_season_start", self.cooling_season_start),
                parse_month_day("cooling_season_end", self.cooling_season_end))


CommissionedForm = Literal["armax", "picnn-mass"]
COMMISSIONED_FORMS: tuple[CommissionedForm, ...] = ("armax", "picnn-mass")


class CommissioningSettings(_Section):
    """How a room without a hand-placed model commissions itself (``service.lifecycle``).

    ``enabled``: None commissions a room whose ``models`` is empty (the default), True or
    False decide for the room; a room with ``models`` runs them as placed and is not
    commissioned. Days and hours are of the site's clock.
    """

    enabled: bool | None = None
    #: the valve follows the excitation while no model acts (false: the plain thermostat
    #: records)
    excitation: bool = True
    #: ... where the room is this far inside the band, K
    excitation_margin_k: float = Field(0.5, ge=0, le=3)
    #: the excitation's seed (None: drawn from the room's name, recorded in the audit)
    excitation_seed: int | None = Field(None, ge=0, le=2**32 - 1)
    min_days: float = Field(7.0, gt=0, le=365)
    holdout_days: float = Field(2.0, gt=0, le=60)
    #: at least 12 h: the shadow is scored by 6-hour rollouts that start inside it
    shadow_hours: float = Field(24.0, ge=12, le=24 * 30)
    retrain_days: float = Field(7.0, gt=0, le=365)
    #: after a rejected or failed training job, the next one waits this long, h
    retry_hours: float = Field(24.0, gt=0, le=24 * 30)
    forms: list[CommissionedForm] = Field(
        default_factory=lambda: list(COMMISSIONED_FORMS), min_length=1, max_length=2)
    #: at most this share of the shadow's cycles may end without a usable plan
    shadow_max_failure_share: float = Field(0.1, ge=0, le=1)
    #: a version plans with the panels' capacity its training job measured in the site's data
    #: (the most heat of one 20-minute period, per supply mode) instead of ``max_heat_kwh``
    estimate_capacity: bool = True
    #: the pulse periods the excitation measures in turn, s (whole minutes dividing 1200): the
    #: room's valve then pulses at the longest whose swing is within ``pulse_swing_k``
    #: (models.control.pulse); fewer than two: ``pwm_period_s`` is kept
    pulse_periods_s: list[int] = Field(default_factory=lambda: list(PULSE_PERIODS_S),
                                       max_length=6)
    #: the most a pulse may swing the room temperature, K (less than the thermostat's
    #: hysteresis: a pulse should not move the room more than the rule it replaces)
    pulse_swing_k: float = Field(0.4, gt=0, le=3)
    #: pulsing samples each period needs (and steady ones in all) before the choice
    pulse_min_samples: int = Field(6, ge=3, le=500)

    @model_validator(mode="after")
    def _holdout_inside(self) -> CommissioningSettings:
        if self.holdout_days >= self.min_days:
            raise ValueError(f"commissioning: holdout_days ({self.holdout_days:g}) must be less "
                             f"than min_days ({self.min_days:g})")
        bad = [p for p in self.pulse_periods_s
               if p < 60 or p % 60 or BASE_PERIOD_S % p]
        if bad or len(set(self.pulse_periods_s)) != len(self.pulse_periods_s):
            raise ValueError(f"commissioning: pulse_periods_s must be distinct whole minutes "
                             f"dividing {BASE_PERIOD_S} s, got {self.pulse_periods_s}")
        return self

    def measures_pulse(self) -> bool:
        """The excitation measures the pulse period (two candidates or more)."""
        return self.excitation and len(self.pulse_periods_s) >= 2


class TrainingSettings(_Section):
    """The site's training jobs (``icnn-mpc commission`` in a process of its own, one at a
    time): where versions live and what a job may use."""

    #: the versions' folder (None: ``models`` beside the store)
    registry: Path | None = None
    nice: int = Field(10, ge=0, le=19)
    cpu_seconds: int = Field(3600, ge=10, le=86400)
    memory_mib: int = Field(4096, ge=256, le=1 << 20)
    #: a job running longer than this is stopped and counts as failed, wall s
    timeout_s: float = Field(7200.0, gt=0, le=86400)


class RoomSettings(_Section):
    """One controlled room."""

    name: Name
    base: str | None = None
    models: list[Path] = Field(default_factory=list, max_length=4)
    steps: str | None = None
    max_heat_kwh: float = Field(0.25, gt=0, le=100)
    #: pulse-width period of the MPC's valve commands, s: a whole number of minutes dividing the
    #: 20-minute cycle; each command stays valid for two cycles whatever its period
    pwm_period_s: int = Field(DEFAULT_PWM_PERIOD_S, ge=60, le=BASE_PERIOD_S)
    supply_mode: Literal["auto", "cooling", "heating"] = "auto"
    solver: str = DEFAULT_SOLVER
    solve_time_limit_s: float = Field(10.0, gt=0, le=600)
    input_weight: float = Field(1.0, ge=0, le=1e6)
    slack_weight: float = Field(100.0, gt=0, le=1e9)
    slack_linear_weight: float = Field(1000.0, ge=0, le=1e9)
    enforce_lower_bound: bool = True
    #: the MPC plans against the comfort band narrowed by this margin on both sides, K (0: the
    #: band itself, as in the paper); comfort is judged and kept against the band itself
    planning_margin_k: float = Field(DEFAULT_PLANNING_MARGIN_K, ge=0, le=2)
    #: the safety floor (models.control.decision.safety_floor): outside the band, at least the
    #: thermostat's duty on the supply's side, the valve closed on the other
    safety_floor: bool = True
    #: for this long after the panels fell short (a full-duty period outside the band on the
    #: supply's side that ended further out), the floor keeps at least the thermostat's duty, h
    #: (models.control.shortfall; 0: not at all; at most a week: the controller keeps that
    #: long a record of readings and duties)
    shortfall_memory_h: float = Field(DEFAULT_MEMORY_S / 3600, ge=0, le=168)
    #: the comfort watchdog's budget, K h per 24 h: discomfort the MPC may leave with capacity
    #: unused before the thermostat takes over (models.control.watchdog); 0 turns it off
    comfort_watchdog_kh: float = Field(DEFAULT_BUDGET_KH, ge=0, le=1000)
    #: offset-free planning (models.control.offset): the MPC plans with the mean error of its
    #: model's recent one-step predictions added to every step ("constant") or integrated over
    #: each step's length ("integrating"); "off" plans with the model alone
    offset_correction: Literal["off", "constant", "integrating"] = "off"
    #: usual time between two readings of a sensor, s; a reading is stale after twice that.
    #: "auto": learned per sensor from its traffic, between 1 and 10 minutes (service.inputs)
    sensor_interval_s: Annotated[float, Field(gt=0, le=86400)] | Literal["auto"] = "auto"
    max_age_s: dict[str, float] = Field(default_factory=dict)
    forecast_max_age_s: float = Field(2 * BASE_PERIOD_S, gt=0, le=7 * 86400)
    comfort: ComfortSettings = ComfortSettings()
    thermostat: ThermostatSettings = ThermostatSettings()
    changeover: ChangeoverSettings = ChangeoverSettings()
    commissioning: CommissioningSettings = CommissioningSettings()

    @property
    def commissioned(self) -> bool:
        """The room commissions itself (``service.lifecycle``) rather than running ``models``."""
        if self.models:
            return False
        enabled = self.commissioning.enabled
        return True if enabled is None else enabled

    @model_validator(mode="after")
    def _consistent(self) -> RoomSettings:
        if self.steps is not None:
            parse_steps(self.steps)
        if self.pwm_period_s % 60 or BASE_PERIOD_S % self.pwm_period_s:
            raise ValueError(f"pwm_period_s must be whole minutes dividing {BASE_PERIOD_S} s, "
                             f"got {self.pwm_period_s}")
        if self.solver not in SOLVERS:
            raise ValueError(f"solver {self.solver!r} unknown; choose from {sorted(SOLVERS)}")
        unknown = sorted(set(self.max_age_s) - set(SENSOR_NAMES))
        if unknown:
            raise ValueError(f"max_age_s names unknown sensors {unknown}")
        if any(not (math.isfinite(v) and v > 0) for v in self.max_age_s.values()):
            raise ValueError("max_age_s values must be positive seconds")
        if self.base is not None:
            Topics(self.base)
        return self

    def topics(self, site: str) -> Topics:
        return Topics(self.base) if self.base else Topics.for_room(site, self.name)

    def max_age_of(self, sensor: str) -> float | None:
        """The sensor's configured maximum age, s; None: learned from its traffic."""
        if sensor in self.max_age_s:
            return self.max_age_s[sensor]
        if self.sensor_interval_s == "auto":
            return None
        return STALE_AFTER_INTERVALS * self.sensor_interval_s

    def comfort_band(self, timezone: str) -> ComfortBand:
        return ComfortBand(**self.comfort.model_dump(), timezone=timezone)

    def mpc_settings(self) -> MPCSettings:
        """The MPC's weights and limits of this room (the supply mode is set per cycle)."""
        return MPCSettings(
            input_weight=self.input_weight, slack_weight=self.slack_weight,
            slack_linear_weight=self.slack_linear_weight, max_heat_kwh=self.max_heat_kwh,
            enforce_lower_bound=self.enforce_lower_bound, time_limit_s=self.solve_time_limit_s)

    def planning_band(self, timezone: str) -> ComfortBand:
        """The band the MPC (and the backtest's oracle) plans against: the comfort band
        narrowed by ``planning_margin_k``."""
        return self.comfort_band(timezone).tightened(self.planning_margin_k)

    def offset(self) -> OffsetCorrection | None:
        """The offset correction of ``offset_correction``, or None where it is off."""
        if self.offset_correction == "off":
            return None
        return OffsetCorrection(self.offset_correction)

    def comfort_watchdog(self, timezone: str) -> ComfortWatchdog | None:
        """The comfort watchdog on the room's comfort band, or None where it is turned off."""
        if self.comfort_watchdog_kh == 0:
            return None
        return ComfortWatchdog(self.comfort_band(timezone), self.comfort_watchdog_kh)


class Settings(BaseSettings):
    """Everything ``icnn-mpc serve`` needs; see the module docstring for the sources."""

    model_config = SettingsConfigDict(
        env_prefix=ENV_PREFIX, env_nested_delimiter="__", extra="forbid", frozen=True,
        case_sensitive=False, allow_inf_nan=False,
    )

    site: Name = "site"
    timezone: str = "Europe/Zurich"
    period_s: int = Field(BASE_PERIOD_S, ge=BASE_PERIOD_S, le=BASE_PERIOD_S)
    #: wall seconds in which all rooms of one cycle should have their commands; each room's
    #: solve gets at most its even share of what is left (``Runtime.run_cycle``)
    site_cycle_budget_s: float = Field(45.0, gt=0, le=BASE_PERIOD_S)
    mqtt: MqttSettings = MqttSettings()
    api: ApiSettings = ApiSettings()
    store: StoreSettings = StoreSettings()
    training: TrainingSettings = TrainingSettings()
    rooms: list[RoomSettings] = Field(default_factory=list, max_length=10000)
    api_token: SecretStr | None = None
    api_token_file: Path | None = None
    mqtt_password: SecretStr | None = None
    mqtt_password_file: Path | None = None

    @property
    def registry_path(self) -> Path:
        """Where the model versions live: ``training.registry``, else ``models`` beside the
        store."""
        return self.training.registry or self.store.path.parent / "models"

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        # the TOML file arrives as init arguments; the environment wins over it
        return (env_settings, init_settings)

    @model_validator(mode="after")
    def _consistent(self) -> Settings:
        names = [r.name for r in self.rooms]
        duplicates = sorted({n for n in names if names.count(n) > 1})
        if duplicates:
            raise ValueError(f"rooms: duplicate room names {duplicates}")
        bases = [r.topics(self.site).base for r in self.rooms]
        if len(set(bases)) != len(bases):
            raise ValueError("rooms: two rooms share one MQTT base topic")
        ComfortBand(timezone=self.timezone)
        for room in self.rooms:
            room.comfort_band(self.timezone)
        return self

    # -- secrets ---------------------------------------------------------------------------
    def token(self) -> str | None:
        """The API bearer token, or None (then every change of state is refused)."""
        return _secret(self.api_token, self.api_token_file, "api_token")

    def broker_password(self) -> str | None:
        return _secret(self.mqtt_password, self.mqtt_password_file, "mqtt_password")

    @property
    def availability_topic(self) -> str:
        """The site's availability topic: ``online`` while the controller is connected, the
        retained last will ``offline`` when it is gone (every room's status names it)."""
        return self.mqtt.availability_topic or f"icnn-mpc/{self.site}/controller/availability"


def _secret(value: SecretStr | None, path: Path | None, key: str) -> str | None:
    if value is not None and path is not None:
        raise ConfigError(f"{ENV_PREFIX}{key.upper()} and {ENV_PREFIX}{key.upper()}_FILE are both "
                          "set; give one")
    if path is not None:
        try:
            text = read_secret_file(path)
        except (OSError, UnicodeDecodeError, ValueError) as exc:
            raise ConfigError(f"{ENV_PREFIX}{key.upper()}_FILE: cannot read {path}: "
                              f"{type(exc).__name__}") from None
        return text or None
    return value.get_secret_value() if value is not None else None


def check_token(token: str | None) -> None:
    """Refuse placeholder and short tokens (never prints the token)."""
    if token is None:
        return
    if token.lower() in PLACEHOLDER_TOKENS or len(token) < MIN_TOKEN_LENGTH:
        raise ConfigError(f"api_token: a placeholder or shorter than {MIN_TOKEN_LENGTH} "
                          "characters; generate one, e.g. with `openssl rand -hex 24`")


def _find_secrets(data: Any, where: str = "") -> list[str]:
    found: list[str] = []
    if isinstance(data, dict):
        for key, value in data.items():
            here = f"{where}.{key}" if where else str(key)
            if str(key).lower() in SECRET_KEYS or (str(key).lower().endswith("_file") and str(
                    key).lower().startswith(("api_token", "mqtt_password"))):
                found.append(here)
            found += _find_secrets(value, here)
    elif isinstance(data, list):
        for i, value in enumerate(data):
            found += _find_secrets(value, f"{where}.{i}")
    return found


def load_settings(path: str | Path | None) -> Settings:
    """Settings from the TOML file ``path`` (or none) and the environment.

    Raises :class:`ConfigError` with one line, in which every secret of the environment is
    replaced by ``***``.
    """
    try:
        return _load_settings(path)
    except ConfigError as exc:
        raise ConfigError(redact(str(exc), secrets_from_environment())) from None


def _load_settings(path: str | Path | None) -> Settings:
    data: dict[str, Any] = {}
    if path is not None:
        p = Path(path)
        try:
            data = tomllib.loads(read_bounded(p, MAX_CONFIG_BYTES).decode("utf-8"))
        except FileNotFoundError:
            raise ConfigError(f"config: {p}: no such file") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"config: {p}: not valid TOML: {exc}") from None
        except (OSError, UnicodeDecodeError, ValueError) as exc:
            raise ConfigError(f"config: {p}: cannot read: {type(exc).__name__}") from None
        secrets = _find_secrets(data)
        if secrets:
            raise ConfigError(f"config: {p}: {', '.join(secrets)}: secrets come from the "
                              f"environment ({ENV_PREFIX}API_TOKEN[_FILE], "
                              f"{ENV_PREFIX}MQTT_PASSWORD[_FILE]), never from the file")
    try:
        settings = Settings(**data)
    except ValidationError as exc:
        raise ConfigError("config: " + _first_problem(exc)) from None
    except ConfigError:
        raise
    except ValueError as exc:  # a pydantic-settings source that cannot parse a variable
        raise ConfigError(f"config: {exc}".splitlines()[0]) from None
    check_token(settings.token())
    settings.broker_password()
    return settings


def _first_problem(exc: ValidationError) -> str:
    err = exc.errors()[0]
    where = ".".join(str(p) for p in err["loc"]) or "settings"
    value = err.get("input")
    shown = repr(value)
    shown = shown if len(shown) <= 80 else shown[:77] + "..."  # one short line, even for 1 MB
    # only a single value is echoed: a section's or the whole settings' input holds the secrets
    scalar = value is None or isinstance(value, str | int | float | bool)
    got = "" if err["type"] == "missing" or not scalar else f" (got {shown})"
    msg = err["msg"].removeprefix("Value error, ")
    more = f" (and {exc.error_count() - 1} more)" if exc.error_count() > 1 else ""
    if "token" in where or "password" in where:
        got = ""
    return f"{where}: {msg}{got}{more}"
