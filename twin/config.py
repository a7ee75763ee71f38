"""Configuration of the two-manipulator navigation suite (``configs/suite.toml``).

Extends the one-manipulator models of :mod:`servo.config` with what is in the room:
the magnets, each manipulator's base pose in the world frame of CONTRACT.md, the
navigation target, the patient envelope and the safety supervisor's bounds.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, model_validator

from servo.config import (
    BasePose,
    ControllerConfig,
    FixtureConfig,
    Manipulator,
    Model,
    NonNeg,
    Pos,
    Real,
    ServoTiming,
    validate_model,
)
from servo.sources import ConfigError, load_toml_with_sources

MANIPULATORS = ("left", "right")


class Magnet(Model):
    """A uniformly magnetized NdFeB block in its own frame (the paper's Fig. 1 frame:
    z the face normal toward the patient, y up at home), centred at the frame origin."""

    shape: Literal["cuboid", "cylinder"]
    dimension_m: list[Pos] = Field(
        description="(a, b, c) for a cuboid, (diameter, height) for a cylinder"
    )
    polarization_T: tuple[Real, Real, Real] = Field(description="J in the magnet frame, T")
    density_kg_m3: Pos

    @model_validator(mode="after")
    def _check(self) -> Magnet:
        n = 3 if self.shape == "cuboid" else 2
        if len(self.dimension_m) != n:
            raise ValueError(
                f"dimension_m must have {n} entries for a {self.shape}; got {len(self.dimension_m)}"
            )
        j = math.sqrt(sum(x * x for x in self.polarization_T))
        if not 0 < j <= 1.45:
            raise ValueError(f"|polarization_T| must be in (0, 1.45] T (NdFeB); got {j:.3f}")
        return self

    @property
    def volume_m3(self) -> float:
        d = self.dimension_m
        if self.shape == "cuboid":
            return d[0] * d[1] * d[2]
        return math.pi * d[0] ** 2 / 4 * d[1]

    @property
    def mass_kg(self) -> float:
        return self.volume_m3 * self.density_kg_m3


class Side(Model):
    base: BasePose


class Target(Model):
    point_m: tuple[Real, Real, Real]
    navigation_radius_m: Pos
    field_magnitude_T: Pos
    field_magnitude_choices_T: list[Pos]
    min_field_during_rotation_T: Pos
    direction_tolerance_rad: Pos
    magnitude_tolerance: Annotated[float, Field(gt=0, lt=1)]


class Envelope(Model):
    """The patient: a cylinder about the world z axis that no magnet body enters."""

    radius_m: Pos
    half_length_m: Pos
    magnet_clearance_m: NonNeg


class Safety(Model):
    heartbeat_timeout_s: Pos
    following_error_max: tuple[Pos, Pos, Pos] = Field(description="zeta m, theta rad, phi rad")
    lag_warn_s: Pos
    lag_fault_s: Pos
    jog_max_age_s: Pos = Field(
        default=1.0,  # a site's suite file of before 2026-12-21 has none: the suite's value
        description="a jog that reaches the live loop later than this after the server "
        "received it is refused (503 late), not executed late, s",
    )
    stop_detection_s: Pos
    stale_telemetry_s: Pos
    soft_limit_slowdown_zone: tuple[Pos, Pos, Pos] = Field(description="zeta m, theta rad, phi rad")
    standstill_velocity: tuple[Pos, Pos, Pos] = Field(
        description="zeta m/s, theta rad/s, phi rad/s"
    )
    standstill_dwell_s: Pos
    standstill_settle_max_s: Pos
    pacemaker_line_T: Pos
    max_live_run_s: Pos = Field(description="longest live experiment or identification, s")


class SuiteConfig(Model):
    kind: Literal["suite"]
    name: str
    servo: ServoTiming
    manipulator: Manipulator
    controller: ControllerConfig
    magnet: Magnet
    left: Side
    right: Side
    target: Target
    envelope: Envelope
    safety: Safety

    @model_validator(mode="after")
    def _check(self) -> SuiteConfig:
        m = self.magnet.mass_kg
        mm = self.manipulator.mechanism.M_M
        if abs(m - mm) > 0.05 * mm:
            raise ValueError(
                f"magnet volume x density = {m:.1f} kg must match "
                f"manipulator.mechanism.M_M = {mm} kg within 5 %"
            )
        if not self.manipulator.joints.zeta.enabled:
            raise ValueError(
                "the suite's manipulators have a Zeta joint: "
                "manipulator.joints.zeta.enabled must be true"
            )
        le = self.controller.load_estimate
        if le is not None and le.measured:
            # the table is the fixture's air piston; a measured one also ends the emulated
            # error of the whole T_m-hat, the magnetic torques included
            raise ValueError(
                "controller.load_estimate is the fixture's air-piston table; the suite has "
                "no piston (its T_m-hat is the magnetic model's)"
            )
        return self

    @property
    def manipulator_names(self) -> tuple[str, ...]:
        return MANIPULATORS

    def side(self, name: str) -> Side:
        if name not in MANIPULATORS:
            raise KeyError(name)
        return getattr(self, name)


def load_suite(path: str | Path) -> SuiteConfig:
    """Load ``configs/suite.toml``; raises :class:`ConfigError` with a one-line reason."""
    src = load_toml_with_sources(path)
    cfg = validate_model(SuiteConfig, src.data, Path(path).stem)
    assert isinstance(cfg, SuiteConfig)
    return cfg


def load_config(
    path: str | Path, fragments: Sequence[str | Path] = ()
) -> SuiteConfig | FixtureConfig:
    """Load either kind of configuration, chosen by its ``kind`` key, with identified
    ``fragments`` (``mns identify --fragment``) laid over it (:mod:`servo.id_fragment`).

    The suite's ``[manipulator]`` table is both manipulators' (one build, two copies):
    a fragment identified on either applies to both."""
    if fragments:
        from servo.id_fragment import merged_data  # noqa: PLC0415

        data = merged_data(path, fragments)
    else:
        data = load_toml_with_sources(path).data
    kind = data.get("kind")
    models: dict[str, type[Model]] = {"suite": SuiteConfig, "fixture": FixtureConfig}
    model = models.get(str(kind))
    if model is None:
        raise ConfigError(f"{Path(path).stem}.kind must be 'suite' or 'fixture'; got {kind!r}")
    cfg = validate_model(model, data, Path(path).stem)
    assert isinstance(cfg, SuiteConfig | FixtureConfig)
    return cfg


DEFAULT_SUITE = Path(__file__).resolve().parent.parent / "configs" / "suite.toml"
DEFAULT_FIXTURE = Path(__file__).resolve().parent.parent / "configs" / "fixture.toml"
