"""Configuration models of one manipulator, its servo and the paper's test fixture.

All quantities SI (m, rad, s, kg, N, N·m) unless the name says otherwise
(``*_pct`` are percentages of the motor's rated torque).  Models are frozen pydantic
models with ``extra="forbid"``; :func:`load_fixture` reads ``configs/fixture.toml``.
The suite (two manipulators, magnets, patient) extends these in :mod:`twin.config`.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from servo.sources import ConfigError, format_validation_error, load_toml_with_sources

JOINTS = ("zeta", "theta", "phi")

Pos = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNeg = Annotated[float, Field(ge=0, allow_inf_nan=False)]
Real = Annotated[float, Field(allow_inf_nan=False)]


class Model(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class Mechanism(Model):
    """Masses, inertias, distances and drive constants of eqs. (1)-(7).

    Inertias in kg·m², masses in kg, distances in m.  ``P`` is the leadscrew constant in
    rad/m (leadscrew shaft angle per metre of zeta), as the paper uses it in eq. (4).
    ``k`` is the combined cable stiffness in N/m of eq. (2).
    """

    M_M: Pos = Field(description="magnet mass, kg")
    M_Q: Pos = Field(description="yoke mass, kg")
    M_OC: Pos = Field(description="mass of other components moving with zeta, kg")
    I_M: tuple[Pos, Pos, Pos] = Field(description="magnet principal inertias Ix, Iy, Iz, kg·m²")
    I_Qz: Pos = Field(description="yoke inertia about z, kg·m²")
    d1: NonNeg = Field(description="phi axis to yoke centre of mass, m")
    d2: NonNeg = Field(description="yoke to other components' centre of mass, m")
    d3: NonNeg = Field(description="phi axis to magnet centre, m")
    L1: Pos = Field(description="base origin to phi axis at zeta = 0, m")
    N_Z: Pos
    P: Pos = Field(description="leadscrew constant, rad of leadscrew per m of zeta")
    I_Z: Pos
    I_ZR: NonNeg
    I_LS: NonNeg
    N_T1: Pos
    N_T2: Pos
    I_T: Pos
    I_TR1: NonNeg
    I_TR2: NonNeg
    I_TS: NonNeg
    N_P: Annotated[float, Field(gt=1, allow_inf_nan=False)]
    I_P: Pos
    I_PR: NonNeg
    I_PS: NonNeg
    r_phi: Pos = Field(description="magnet plate radius, m")
    r_alpha: Pos = Field(description="cable drum radius, m")
    k: Pos = Field(description="combined cable stiffness, N/m")
    cable_damping_ratio: Annotated[float, Field(ge=0, lt=1, allow_inf_nan=False)] = Field(
        description="damping ratio of the cable mode (a damper in parallel with k)"
    )


class Motor(Model):
    """An AC servo motor with its amplifier.

    ``gain_table_ratio`` is delivered torque / commanded torque at the commanded torques
    ``gain_table_torque_Nm`` (Sec. III: measured gain table used as a lookup).
    """

    rated_torque_Nm: Pos
    peak_torque_Nm: Pos
    rated_speed_rad_s: Pos
    max_speed_rad_s: Pos
    gain_table_torque_Nm: list[NonNeg]
    gain_table_ratio: list[Pos]
    encoder_bits: Annotated[int, Field(ge=8, le=32)]
    brake_torque_Nm: Pos = Field(description="holding brake torque at the motor shaft, N·m")

    @model_validator(mode="after")
    def _check(self) -> Motor:
        if self.peak_torque_Nm < self.rated_torque_Nm:
            raise ValueError(
                f"peak_torque_Nm must be >= rated_torque_Nm; got {self.peak_torque_Nm} < "
                f"{self.rated_torque_Nm}"
            )
        t = self.gain_table_torque_Nm
        if len(t) != len(self.gain_table_ratio) or len(t) < 2:
            raise ValueError(
                "gain_table_torque_Nm and gain_table_ratio must have the same length >= 2"
            )
        if any(b <= a for a, b in zip(t, t[1:], strict=False)):
            raise ValueError("gain_table_torque_Nm must be strictly increasing")
        return self


class Friction(Model):
    """Friction of one joint referred to its motor shaft (Sec. III).

    Pairs are (positive, negative) direction of motor velocity.  Coulomb and stiction
    are percentages of rated motor torque; viscous is the percentage of rated torque
    spent at rated motor speed.  ``backdrive_factor`` multiplies Coulomb and viscous
    loss while the load back-drives the motor (power flowing from load to motor), the
    paper's explanation of the loops in Fig. 5.  ``stiction_ripple`` is the relative
    amplitude of the breakaway's position dependence with period
    ``stiction_ripple_period_rad`` of motor angle.  ``load_coefficient`` adds that
    fraction of the load torque (at the motor shaft) to the stiction (gear friction
    grows with transmitted torque; Sec. III: Phi's stiction is load dependent, its
    Coulomb friction less so, and the kernel leaves Coulomb alone).
    """

    coulomb_pct: tuple[NonNeg, NonNeg]
    stiction_pct: tuple[NonNeg, NonNeg]
    viscous_pct_at_rated_speed: tuple[NonNeg, NonNeg]
    stribeck_velocity_rad_s: Pos
    bristle_stiffness_Nm_per_rad: Pos
    bristle_damping_Nms_per_rad: NonNeg
    backdrive_factor: Annotated[float, Field(ge=1, allow_inf_nan=False)]
    stiction_ripple: Annotated[float, Field(ge=0, lt=1, allow_inf_nan=False)]
    stiction_ripple_period_rad: Pos
    load_coefficient: NonNeg


class Limits(Model):
    """Joint limits in joint units (m for zeta, rad for theta and phi)."""

    hard: tuple[Real, Real]
    soft: tuple[Real, Real]
    velocity_max: Pos
    acceleration_max: Pos
    jog_velocity_max: Pos

    @model_validator(mode="after")
    def _check(self) -> Limits:
        h0, h1 = self.hard
        s0, s1 = self.soft
        if not h0 < h1:
            raise ValueError(f"hard must be increasing; got [{h0}, {h1}]")
        if not (h0 <= s0 < s1 <= h1):
            raise ValueError(f"soft [{s0}, {s1}] must lie within hard [{h0}, {h1}]")
        if self.jog_velocity_max > self.velocity_max:
            raise ValueError(
                f"jog_velocity_max must be <= velocity_max; got {self.jog_velocity_max} > "
                f"{self.velocity_max}"
            )
        return self


class Joint(Model):
    enabled: bool = True
    motor: Motor
    friction: Friction
    limits: Limits


class ZetaPhiBound(Model):
    """Requirement (vi): zeta <= zeta_max_at_phi0 - drop * (1 - cos(phi)) / (1 - cos(phi_ref))."""

    zeta_max_at_phi0: Real
    drop: NonNeg
    phi_ref: Annotated[float, Field(gt=0, le=math.pi / 2, allow_inf_nan=False)]

    def zeta_max(self, phi: float) -> float:
        return self.zeta_max_at_phi0 - self.drop * (1 - math.cos(phi)) / (
            1 - math.cos(self.phi_ref)
        )


class Joints(Model):
    zeta: Joint
    theta: Joint
    phi: Joint

    def __getitem__(self, name: str) -> Joint:
        return getattr(self, name)


class Manipulator(Model):
    mechanism: Mechanism
    joints: Joints
    zeta_phi_bound: ZetaPhiBound


class LinearLoop(Model):
    """C(s) = gain * prod(s - zeros) / prod(s - poles); input error (rad or m), output
    acceleration (rad/s² or m/s²)."""

    gain: Pos
    zeros: list[Real]
    poles: list[Real]

    @model_validator(mode="after")
    def _check(self) -> LinearLoop:
        if len(self.zeros) > len(self.poles):
            raise ValueError("zeros must not outnumber poles (C(s) must be proper)")
        if any(p >= 0 for p in self.poles):
            raise ValueError(f"poles must be in the open left half plane; got {self.poles}")
        return self


class CTCConfig(Model):
    zeta: LinearLoop
    theta: LinearLoop
    phi: LinearLoop
    magnetic_estimate_error: Annotated[float, Field(ge=-1, le=1, allow_inf_nan=False)]
    friction_compensation: Annotated[float, Field(ge=0, le=1.5, allow_inf_nan=False)]
    friction_smoothing_velocity_rad_s: Pos = Field(
        description="motor-shaft velocity over which the Coulomb compensation changes sign "
        "(tanh boundary layer), rad/s"
    )


class PIDGains(Model):
    """Parallel PID on the joint error, output motor torque in N·m (gains per rad or m)."""

    kp: NonNeg
    ki: NonNeg
    kd: NonNeg
    derivative_filter_s: Pos
    integrator_limit_Nm: Pos


class PIDConfig(Model):
    zeta: PIDGains
    theta: PIDGains
    phi: PIDGains


class HinfWeights(Model):
    """Weights of eq. (12): W1, W2 constants; W3 first-order low-pass; W4 high-pass."""

    W1: Pos
    W2: Pos
    W3_gain: Pos
    W3_corner_rad_s: Pos
    W4_gain: Pos
    W4_corner_rad_s: Pos
    plant_pole_shift_rad_s: Pos


class LoadEstimate(Model):
    """A measured table of the position-dependent load on Phi (the fixture's air piston),
    N·m at the joint over phi in rad, that the computed-torque loop uses as its T_m-hat in
    place of the emulated ``(1 - magnetic_estimate_error)`` x the true torque.  Empty
    ``torque_Nm``: none measured (``mns identify load`` writes one in a fragment)."""

    phi_rad: list[Real]
    torque_Nm: list[Real]

    @model_validator(mode="after")
    def _check(self) -> LoadEstimate:
        if not self.torque_Nm and not self.phi_rad:
            return self
        if len(self.phi_rad) != len(self.torque_Nm) or len(self.phi_rad) < 2:
            raise ValueError("phi_rad and torque_Nm must have the same length >= 2")
        if any(b <= a for a, b in zip(self.phi_rad, self.phi_rad[1:], strict=False)):
            raise ValueError("phi_rad must be strictly increasing")
        return self

    @property
    def measured(self) -> bool:
        return bool(self.torque_Nm)


class ControllerConfig(Model):
    ctc: CTCConfig
    pid: PIDConfig
    hinf: HinfWeights
    load_estimate: LoadEstimate | None = None


class ServoTiming(Model):
    period_s: Pos
    substeps: Annotated[int, Field(ge=1, le=64)]
    planner_period_s: Annotated[float, Field(ge=0.01, le=0.05)]
    encoder_noise_counts: NonNeg = 0.0

    @field_validator("period_s")
    @classmethod
    def _period(cls, v: float) -> float:
        if v > 0.01:
            raise ValueError(f"must be <= 0.01 s; got {v}")
        return v


class AirPiston(Model):
    """The fixture's air piston (Sec. V): torque on Phi in N·m as a function of phi in rad."""

    phi_rad: list[Real]
    torque_Nm: list[Real]
    pressure_psi: Pos

    @model_validator(mode="after")
    def _check(self) -> AirPiston:
        if len(self.phi_rad) != len(self.torque_Nm) or len(self.phi_rad) < 2:
            raise ValueError("phi_rad and torque_Nm must have the same length >= 2")
        if any(b <= a for a, b in zip(self.phi_rad, self.phi_rad[1:], strict=False)):
            raise ValueError("phi_rad must be strictly increasing")
        return self


class BasePose(Model):
    """A manipulator's base frame in the world: origin (m), rotation about world +y
    (yaw, rad) and pod tilt gamma (rad) of eq. (1)."""

    position_m: tuple[Real, Real, Real]
    yaw_rad: Real
    gamma_rad: Annotated[float, Field(ge=-math.pi / 4, le=math.pi / 4, allow_inf_nan=False)]


class FixtureConfig(Model):
    kind: Literal["fixture"]
    name: str
    servo: ServoTiming
    manipulator: Manipulator
    controller: ControllerConfig
    base: BasePose
    air_piston: AirPiston

    @model_validator(mode="after")
    def _no_zeta(self) -> FixtureConfig:
        if self.manipulator.joints.zeta.enabled:
            raise ValueError(
                "the fixture has no Zeta joint: manipulator.joints.zeta.enabled must be false"
            )
        return self

    @property
    def manipulator_names(self) -> tuple[str, ...]:
        return ("left",)


def validate_model(cls: type[Model], data: dict, prefix: str) -> Model:
    try:
        return cls.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(prefix, exc)) from None


def load_fixture(path: str | Path) -> FixtureConfig:
    """Load ``configs/fixture.toml``; raises :class:`ConfigError` with a one-line reason."""
    src = load_toml_with_sources(path)
    cfg = validate_model(FixtureConfig, src.data, Path(path).stem)
    assert isinstance(cfg, FixtureConfig)
    return cfg
