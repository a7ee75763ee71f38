"""Background jobs and the tool runner behind ``/ik``, ``/experiments``, ``/identify``.

The tools run as the ``mns`` command line itself (``python -m app.cli ... --json``) in
a child process: the answer is by construction the CLI's JSON of CONTRACT.md, a long
numba run never holds the web process's GIL, and a runaway job can be killed.  For
``/ik`` exit 2 (bad arguments) becomes 422; ``/experiments`` and ``/identify`` check
their arguments before they queue a job (422 then), so a job's exit 2 or 1 is a failed
job.  One job runs at a time; at most
``MAX_QUEUED`` wait (429 beyond).  ``GET /jobs/{id}`` polls (service, admin).
"""

from __future__ import annotations

import importlib.util
import json
import os
import queue
import secrets
import subprocess
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Depends, Request
from pydantic import BaseModel, Field

from app.deps import ServiceOrAdmin
from app.errors import ApiError
from app.routes.models import errors

router = APIRouter(tags=["jobs"])

MAX_QUEUED = 4
#: a finished job is kept this long for its poll, s, and at most KEEP_MAX of them (the
#: oldest go first): a result can be tens of MB (a long sine at the servo rate), and the
#: web process lives for months
KEEP_S = 3600.0
KEEP_MAX = 50
ROOT = Path(__file__).resolve().parents[2]


def tool_available(command: str) -> bool:
    return importlib.util.find_spec(f"app.commands.{command}") is not None


@dataclass
class ToolResult:
    returncode: int
    result: dict[str, Any] | None
    error: str | None


def run_tool(argv: list[str], timeout_s: float) -> ToolResult:
    """``mns <argv> --json`` in a child process."""
    cmd = [sys.executable, "-m", "app.cli", *argv, "--json"]
    try:
        p = subprocess.run(
            cmd, capture_output=True, text=True, timeout=timeout_s, cwd=ROOT, env=os.environ.copy()
        )
    except subprocess.TimeoutExpired:
        return ToolResult(-1, None, f"timed out after {timeout_s:.0f} s")
    lines = [s for s in p.stderr.strip().splitlines() if s.strip()]
    err = lines[-1] if lines else None
    try:  # a failed run (exit 1) may still print its answer: mns ik's unreachable target
        result = json.loads(p.stdout) if p.returncode in (0, 1) else None
    except ValueError:
        result = None
    if not isinstance(result, dict):
        result = None
    if p.returncode != 0:
        return ToolResult(p.returncode, result, err or f"exit {p.returncode}")
    if result is None:
        return ToolResult(1, None, "the tool did not print one JSON object")
    return ToolResult(0, result, None)


@dataclass
class Job:
    id: str
    kind: str
    user: str
    argv: list[str]
    status: str = "queued"  # queued, running, done, failed
    created_utc: str = field(default_factory=lambda: time.strftime("%Y-%m-%dT%H:%M:%SZ"))
    finished_utc: str | None = None
    result: dict[str, Any] | None = None
    error: str | None = None
    cleanup: list[str] = field(default_factory=list)


class JobManager:
    def __init__(self, timeout_s: float) -> None:
        self.timeout_s = timeout_s
        self.jobs: dict[str, Job] = {}
        #: when each finished job was first seen finished (monotonic s)
        self._finished: dict[str, float] = {}
        self._q: queue.Queue[Job | None] = queue.Queue()
        self._thread = threading.Thread(target=self._run, name="mns-jobs", daemon=True)
        self._thread.start()

    def purge(self, now: float | None = None) -> None:
        """Forget finished jobs older than :data:`KEEP_S`, and the oldest past
        :data:`KEEP_MAX`; running and queued ones stay."""
        now = time.monotonic() if now is None else now
        for job_id, job in list(self.jobs.items()):
            if job.status in ("done", "failed"):
                self._finished.setdefault(job_id, now)
        old = sorted(self._finished, key=self._finished.__getitem__)
        drop = [j for j in old if now - self._finished[j] > KEEP_S]
        drop += [j for j in old if j not in drop][: max(0, len(old) - len(drop) - KEEP_MAX)]
        for job_id in drop:
            self.jobs.pop(job_id, None)
            self._finished.pop(job_id, None)

    def get(self, job_id: str) -> Job | None:
        self.purge()
        return self.jobs.get(job_id)

    def submit(
        self, kind: str, user: str, argv: list[str], cleanup: list[str] | None = None
    ) -> Job:
        self.purge()
        if self._q.qsize() >= MAX_QUEUED:
            raise ApiError(429, "busy", f"{MAX_QUEUED} jobs are waiting; try again later")
        job = Job(secrets.token_hex(8), kind, user, argv, cleanup=cleanup or [])
        self.jobs[job.id] = job
        self._q.put(job)
        return job

    def track(self, kind: str, user: str) -> Job:
        """A job that something else runs (a live experiment followed by the web side)."""
        self.purge()
        job = Job(secrets.token_hex(8), kind, user, [], cleanup=[])
        job.status = "running"
        self.jobs[job.id] = job
        return job

    def _run(self) -> None:
        while True:
            job = self._q.get()
            if job is None:
                return
            job.status = "running"
            res = run_tool(job.argv, self.timeout_s)
            job.result, job.error = res.result, res.error
            job.status = "done" if res.returncode == 0 else "failed"
            job.finished_utc = time.strftime("%Y-%m-%dT%H:%M:%SZ")
            for f in job.cleanup:
                Path(f).unlink(missing_ok=True)

    def close(self) -> None:
        self._q.put(None)


class JobOut(BaseModel):
    id: str
    kind: str = Field(description="experiment or identify")
    user: str
    status: str = Field(description="queued, running, done or failed")
    created_utc: str
    finished_utc: str | None = None
    result: dict[str, Any] | None = Field(
        default=None,
        description="the CLI's JSON (CONTRACT.md); a failed run's too, when it printed one "
        "(it says why, e.g. an estimate's reason)",
    )
    error: str | None = Field(default=None, description="why it failed, one line")
    poll: str = Field(description="where to poll")


def job_out(job: Job) -> JobOut:
    d = asdict(job)
    d.pop("argv")
    d.pop("cleanup")
    return JobOut(**d, poll=f"/api/v1/jobs/{job.id}")


def get_jobs(request: Request) -> JobManager:
    return request.app.state.jobs


Jobs = Annotated[JobManager, Depends(get_jobs)]


@router.get("/jobs/{job_id}", response_model=JobOut, responses=errors(401, 403, 404))
async def get_job(job_id: str, user: ServiceOrAdmin, jobs: Jobs) -> JobOut:
    job = jobs.get(job_id)
    if job is None:
        raise ApiError(
            404, "not_found", f"no job {job_id!r} (a finished job is kept {KEEP_S / 60:.0f} min)"
        )
    return job_out(job)
