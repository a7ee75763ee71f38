"""``POST /experiments`` and ``POST /identify``: the options and answers of
``mns experiment`` and ``mns identify`` (service role), as background jobs (202).

``"target": "sim"`` (default) runs on a separate simulated twin; ``"live"`` needs the
lease and runs on the live loop under the supervisor.
"""

from __future__ import annotations

import asyncio
import functools
import math
import time
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Request
from pydantic import Field, field_validator, model_validator
from starlette.concurrency import run_in_threadpool

from app import recordings
from app.deps import Audit, Db, Live, Service, call_worker, from_login
from app.errors import ApiError
from app.routes.jobs import JobOut, Jobs, job_out, run_tool
from app.routes.models import Finite, JointName, Listed, Manipulator, Strict, errors

router = APIRouter(tags=["experiments"])
#: how long a live identification waits for its window to be on disk, wall s (the
#: recorder writes every 0.25 s of simulated time; the loop keeps within 0.1 s of wall)
RECORDING_WAIT_S = 10.0

ConfigName = Literal["suite", "fixture"]
Target = Literal["sim", "live"]


@functools.cache
def _fixture() -> Any:
    from twin.config import DEFAULT_FIXTURE, load_config

    return load_config(DEFAULT_FIXTURE)


def _check_sim(body: ExperimentIn, request: Request) -> None:
    """The run's own checks (limits, planner, duration) before a job is queued: what the
    command line would refuse with exit 2 is a 422 here, not a job that fails."""
    from servo.experiments import ExperimentError, check_experiment

    cfg = _fixture() if body.config == "fixture" else request.app.state.cfg
    try:
        check_experiment(
            cfg, kind=body.kind, joint=body.joint, amplitude=body.amplitude_si,
            manipulator=body.manipulator, controller=body.controller,
            move_time=body.move_time_s if body.kind == "step" else None,
            duration=body.duration_s, frequency=body.frequency_hz, cycles=body.cycles,
            sample_rate=body.sample_rate_hz,
        )  # fmt: skip
    except ExperimentError as exc:
        raise ApiError(422, "invalid", str(exc)) from None


def _config_path(request: Request, name: str) -> str:
    if name == "fixture":
        from twin.config import DEFAULT_FIXTURE

        return str(DEFAULT_FIXTURE)
    return str(request.app.state.settings.config_path())


#: the largest zeta step or sine peak a body may ask, mm
ZETA_AMPLITUDE_MAX_MM = 300.0


class ExperimentIn(Strict):
    kind: Literal["step", "sine"] = Field(description="a step or a sine reference")
    joint: JointName
    amplitude: Annotated[float, Field(allow_inf_nan=False, ge=-math.pi, le=math.pi)] | None = Field(
        default=None,
        description="step size or sine peak in SI: m (zeta, within 0.3) or rad; or give "
        "the CLI's amplitude_deg or amplitude_mm instead (exactly one of the three)",
    )
    amplitude_deg: Annotated[float, Field(allow_inf_nan=False, ge=-180, le=180)] | None = Field(
        default=None, description="theta, phi: step size or sine peak, deg (as the CLI's option)"
    )
    amplitude_mm: (
        Annotated[
            float, Field(allow_inf_nan=False, ge=-ZETA_AMPLITUDE_MAX_MM, le=ZETA_AMPLITUDE_MAX_MM)
        ]
        | None
    ) = Field(default=None, description="zeta: step size or sine peak, mm (as the CLI's option)")
    frequency_hz: Annotated[float, Field(gt=0, le=100, allow_inf_nan=False)] | None = Field(
        default=None, description="sine frequency, Hz (sine only)"
    )
    cycles: Annotated[int, Field(ge=1, le=100)] = Field(default=3, description="sine cycles")
    manipulator: Manipulator = "left"
    controller: Literal["ctc", "pid"] = "ctc"
    move_time_s: Annotated[float, Field(gt=0, le=60, allow_inf_nan=False)] | None = Field(
        default=None, description="step move time, s (default: the fastest the limits allow)"
    )
    duration_s: Annotated[float, Field(ge=0.05, le=120, allow_inf_nan=False)] | None = Field(
        default=None, description="run length, s (default: 1 s for a step, the cycles for a sine)"
    )
    sample_rate_hz: Annotated[float, Field(gt=0, le=2000, allow_inf_nan=False)] | None = Field(
        default=None, description="output sample rate, Hz (default: the servo rate)"
    )
    config: ConfigName = Field(
        default="suite",
        description="the server's suite (default: the machine this server runs) or the "
        "fixture (mns experiment's default; give \"fixture\" for the same run as the CLI's)",
    )
    target: Target = "sim"

    @model_validator(mode="after")
    def _check(self) -> ExperimentIn:
        given = [self.amplitude, self.amplitude_deg, self.amplitude_mm]
        if sum(a is not None for a in given) != 1:
            raise ValueError("give one of amplitude (m or rad), amplitude_deg, amplitude_mm")
        if self.amplitude is not None:  # as the CLI's option, for the run and its audit
            if self.joint == "zeta":
                if abs(self.amplitude) > ZETA_AMPLITUDE_MAX_MM * 1e-3:
                    raise ValueError(
                        f"zeta's amplitude is in m: within {ZETA_AMPLITUDE_MAX_MM * 1e-3:g}"
                    )
                self.amplitude_mm = self.amplitude * 1e3
            else:
                self.amplitude_deg = math.degrees(self.amplitude)
        if self.joint == "zeta" and self.amplitude_mm is None:
            raise ValueError("zeta is linear: give amplitude (m) or amplitude_mm")
        if self.joint != "zeta" and self.amplitude_deg is None:
            raise ValueError(f"{self.joint} is rotary: give amplitude (rad) or amplitude_deg")
        if self.kind == "sine" and self.frequency_hz is None:
            raise ValueError("a sine needs frequency_hz")
        if self.config == "fixture" and (self.joint == "zeta" or self.manipulator == "right"):
            raise ValueError("the fixture has Theta and Phi of one manipulator only")
        if self.target == "live" and self.config == "fixture":
            raise ValueError('"target": "live" runs on the server\'s suite; the fixture is "sim"')
        if self.target == "live" and self.sample_rate_hz is not None:
            raise ValueError('a live run reports at the servo rate: sample_rate_hz is for "sim"')
        return self

    @property
    def amplitude_si(self) -> float:
        """The amplitude in m (zeta) or rad, as the CLI's option gives it to the run."""
        if self.amplitude is not None:
            return self.amplitude
        if self.joint == "zeta":
            assert self.amplitude_mm is not None
            return self.amplitude_mm * 1e-3
        assert self.amplitude_deg is not None
        return math.radians(self.amplitude_deg)

    def argv(self, config_path: str) -> list[str]:
        a = ["experiment", self.kind, "--joint", self.joint]
        if self.amplitude_deg is not None:
            a += ["--amplitude-deg", repr(self.amplitude_deg)]
        if self.amplitude_mm is not None:
            a += ["--amplitude-mm", repr(self.amplitude_mm)]
        if self.kind == "sine":
            a += ["--frequency", repr(self.frequency_hz), "--cycles", str(self.cycles)]
        if self.config != "fixture":
            a += ["--manipulator", self.manipulator]
        a += ["--controller", self.controller, "--config", config_path]
        for opt, v in (
            ("--move-time", self.move_time_s),
            ("--duration", self.duration_s),
            ("--sample-rate", self.sample_rate_hz),
        ):
            if v is not None:
                a += [opt, repr(v)]
        return a


class IdentifyIn(Strict):
    experiment: Literal["gain", "compliance", "frequency-response", "stiction", "friction", "load"]
    joint: JointName | None = None
    manipulator: Manipulator | None = None
    config: ConfigName | None = Field(
        default=None,
        description="the fixture (default for a simulated run: Sec. III's rigs are the "
        "fixture's) or the server's suite (default with from_recording: its data sheet)",
    )
    from_recording: str | None = Field(
        default=None, max_length=64, description="identify from this recording (GET /recordings)"
    )
    window_s: Annotated[tuple[Finite, Finite], Listed] | None = Field(
        default=None,
        description="with from_recording: only its rows with t0 <= t_s <= t1 (s; a live "
        "identification's answer gives its window)",
    )
    load_degree: Annotated[int, Field(ge=-1, le=8)] | None = Field(
        default=None,
        description="friction: the degree (1..8) of the position-dependent load fitted "
        "beside it (-1 none; a live suite joint needs one: the live answer says which)",
    )
    loaded: bool | None = Field(
        default=None,
        description="stiction from a recording or CSV: the joint carried a load, so the "
        "two directions get their mean (default: true from a recording, a live joint)",
    )
    frequencies_hz: (
        Annotated[
            list[Annotated[float, Field(gt=0, le=2, allow_inf_nan=False)]],
            Field(min_length=1, max_length=6),
        ]
        | None
    ) = Field(
        default=None,
        description="live friction: the large sines' frequencies, Hz (default 0.05, 0.25, 0.4)",
    )
    cycles: Annotated[int, Field(ge=1, le=10)] | None = Field(
        default=None, description="live friction or stiction: cycles per frequency (default 2)"
    )
    target: Target = "sim"

    @field_validator("load_degree")
    @classmethod
    def _degree_is_none_or_a_polynomial(cls, v: int | None) -> int | None:
        if v == 0:  # the command line's rule (--load-degree): a constant is no load model
            raise ValueError("must be -1 (none) or 1..8; got 0")
        return v

    @model_validator(mode="after")
    def _check_options(self) -> IdentifyIn:
        if self.joint == "zeta":
            raise ValueError("the identification experiments are Theta's and Phi's (Sec. III)")
        if self.experiment == "compliance" and self.joint == "theta":
            # the command line's rule (contract review 2026-12-21: answered 202, then the
            # job failed): Sec. III measures "the total compliance on Phi"
            raise ValueError("compliance: the cable's compliance is Phi's (Sec. III); joint phi")
        if self.target == "sim" and self.from_recording is None and self.manipulator == "right":
            raise ValueError("a simulated identification runs on the fixture: manipulator left")
        if self.window_s is not None and (
            self.from_recording is None or not self.window_s[0] < self.window_s[1]
        ):
            raise ValueError("window_s needs from_recording and t0 < t1")
        if self.target == "sim" and self.from_recording is None and self.config == "suite":
            raise ValueError(
                "a simulated identification runs on the fixture (Sec. III's rigs): leave "
                'config out or give "fixture"; "suite" is for from_recording'
            )
        if self.target == "live" and self.from_recording is not None:
            raise ValueError('"target": "live" runs an experiment; from_recording reads one')
        if self.loaded is not None and (
            self.experiment != "stiction" or self.from_recording is None
        ):
            # the command line's rule: a twin run knows whether its piston was vented
            raise ValueError("loaded applies to stiction from_recording only")
        if self.target != "live" and (self.frequencies_hz is not None or self.cycles is not None):
            raise ValueError('frequencies_hz and cycles apply to "target": "live"')
        if self.experiment == "load" and (self.from_recording is not None or self.joint == "theta"):
            raise ValueError(
                "load runs on a fixture twin's Phi: from a recording it needs the vented "
                "friction as a fragment (mns identify load --friction-fragment)"
            )
        return self

    @property
    def config_name(self) -> str:
        """The configuration it runs on: as given, else by where the data come from."""
        if self.config is not None:
            return self.config
        return "fixture" if self.target == "sim" and self.from_recording is None else "suite"

    def argv(self, config_path: str) -> list[str]:
        a = ["identify", self.experiment, "--config", config_path]
        if self.joint:
            a += ["--joint", self.joint]
        if self.manipulator:
            a += ["--manipulator", self.manipulator]
        if self.window_s is not None:
            a += ["--window", repr(float(self.window_s[0])), repr(float(self.window_s[1]))]
        if self.load_degree is not None:
            a += ["--load-degree", str(self.load_degree)]
        if self.loaded is not None:
            a += ["--loaded" if self.loaded else "--no-loaded"]
        return a


async def _live(worker, user, options: dict[str, Any]) -> dict[str, Any]:
    return await call_worker(worker, "live_experiment", {**from_login(user), **options})


async def _wait_live(worker, duration_s: float) -> tuple[Any, str | None]:
    """Poll the live loop until the experiment it runs has a result: (result, None), or
    (None, why it failed)."""
    deadline = time.monotonic() + duration_s + 30.0
    while time.monotonic() < deadline:
        await asyncio.sleep(0.2)
        try:
            r = await worker.call("live_experiment_result", {})
        except Exception as exc:  # noqa: BLE001 - the job reports, the loop goes on
            return None, f"the live loop did not answer: {exc}"
        if r["status"] == "done":
            return r["result"], None
        if r["status"] == "failed":
            return None, str(r["reason"])
    return None, "the live experiment did not finish in time"


async def _follow_live(worker, job, duration_s: float) -> None:
    job.status = "running"
    job.result, job.error = await _wait_live(worker, duration_s)
    job.status = "done" if job.error is None else "failed"
    job.finished_utc = time.strftime("%Y-%m-%dT%H:%M:%SZ")


def _recorded_until(path, t_s: float) -> bool:
    last = recordings.last_time_s(path)
    return last is not None and last >= t_s - 1e-9


async def _follow_live_identify(worker, job, duration_s: float, argv: list[str], db, jobs) -> None:
    """Wait for the live run, then estimate from the session's recording (its float64
    rows over the run's window) in a child process, off the live loop."""
    job.status = "running"
    live, err = await _wait_live(worker, duration_s)
    if err is None:
        path = await run_in_threadpool(recordings.get_path, db, live.get("recording") or "")
        if path is None:
            err = "the session was not recorded: nothing to identify from"
        else:
            # the recorder writes every 0.25 s of simulated time: wait until the run's
            # window is on disk (a fixed wall-time wait cut it short when the loop lagged)
            t0, t1 = live["window_s"]
            deadline = time.monotonic() + RECORDING_WAIT_S
            while not _recorded_until(path, t1) and time.monotonic() < deadline:
                await asyncio.sleep(0.05)
            if not _recorded_until(path, t1):
                err = (f"the recording does not reach the run's end ({t1:.3f} s of simulated "
                       f"time) after {RECORDING_WAIT_S:g} s: nothing identified")  # fmt: skip
        if err is None:
            more = ["--from-recording", str(path), "--window", repr(t0), repr(t1)]
            if "load_degree" in live:
                more += ["--load-degree", str(live["load_degree"])]
            res = await run_in_threadpool(run_tool, [*argv, *more], jobs.timeout_s)
            if res.error is not None:
                err = res.error
            else:
                job.result = {**(res.result or {}), "live": live, "recording": live["recording"],
                              "window_s": live["window_s"]}  # fmt: skip
    job.error = err
    job.status = "done" if err is None else "failed"
    job.finished_utc = time.strftime("%Y-%m-%dT%H:%M:%SZ")


@router.post(
    "/experiments",
    status_code=202,
    response_model=JobOut,
    responses=errors(401, 403, 409, 422, 423, 429),
)
async def experiments(
    body: ExperimentIn, request: Request, user: Service, jobs: Jobs, worker: Live, au: Audit
) -> JobOut:
    params = body.model_dump()
    await au.begin(params)
    if body.target == "live":
        started = await _live(worker, user, params)
        job = jobs.track("experiment", user.name)
        request.app.state.live_jobs = getattr(request.app.state, "live_jobs", set())
        task = asyncio.create_task(_follow_live(worker, job, started["duration_s"]))
        request.app.state.live_jobs.add(task)  # keep a reference until it ends
        task.add_done_callback(request.app.state.live_jobs.discard)
        await au.ok(params, {"job": job.id, "live": True}, status=202)
        return job_out(job)
    await run_in_threadpool(_check_sim, body, request)
    job = jobs.submit("experiment", user.name, body.argv(_config_path(request, body.config)))
    await au.ok(params, {"job": job.id}, status=202)
    return job_out(job)


@router.post(
    "/identify",
    status_code=202,
    response_model=JobOut,
    responses=errors(401, 403, 409, 422, 423, 429),
)
async def identify(
    body: IdentifyIn, request: Request, user: Service, jobs: Jobs, worker: Live, db: Db, au: Audit
) -> JobOut:
    params = body.model_dump()
    await au.begin(params)
    argv = body.argv(_config_path(request, body.config_name))
    if body.target == "live":
        # friction and stiction are reference motions the live loop can run under its
        # supervisor; the gain needs an inertia disk and the compliance a locked load
        if body.experiment not in ("friction", "stiction"):
            raise ApiError(
                422,
                "unsupported",
                f"{body.experiment} needs its rig (an inertia disk, a locked load or a "
                'sweep on the fixture): run it with "target": "sim" or on a recording',
            )
        options = {
            "experiment": body.experiment, "manipulator": body.manipulator,
            "joint": body.joint, "frequencies_hz": body.frequencies_hz, "cycles": body.cycles,
        }  # fmt: skip
        started = await call_worker(worker, "live_identify", {**from_login(user), **options})
        job = jobs.track("identify", user.name)
        live_argv = [
            "identify", body.experiment, "--config", str(request.app.state.settings.config_path()),
            "--manipulator", body.manipulator or "left", "--joint", body.joint or "phi",
        ]  # fmt: skip
        request.app.state.live_jobs = getattr(request.app.state, "live_jobs", set())
        task = asyncio.create_task(
            _follow_live_identify(worker, job, started["duration_s"], live_argv, db, jobs)
        )
        request.app.state.live_jobs.add(task)
        task.add_done_callback(request.app.state.live_jobs.discard)
        await au.ok(params, {"job": job.id, "live": True, "recording": started["recording"]},
                    status=202)  # fmt: skip
        return job_out(job)
    if body.from_recording:
        # its float64 rows, read in the job (as the live path reads them): a CSV export
        # of the whole session ran in the request, gigabytes of text for an hour's
        path = await run_in_threadpool(recordings.get_path, db, body.from_recording)
        if path is None:
            raise ApiError(422, "invalid", f"no recording {body.from_recording!r}")
        argv += ["--from-recording", str(path)]
    job = jobs.submit("identify", user.name, argv)
    await au.ok(params, {"job": job.id}, status=202)
    return job_out(job)
