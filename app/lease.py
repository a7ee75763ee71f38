"""The operator-in-control lease, in simulated time (it lives in the worker).

One holder at a time.  The holder renews it with heartbeats; a lease without a
heartbeat for ``timeout_s`` of simulated time is stale and the supervisor frees it.
A second user gets ``lease_held`` (409) unless they ask for a takeover, which an admin
or a user of the holder's own role may do; the supervisor audits it with both names.
An admin takes even a free lease only by a takeover (403 otherwise): the lease is the
clinician's and the service engineer's, an admin's is an intervention (to reset).

The lease is bound to the holder's login (the ``sid`` of their token or session, kept
by a refresh), not only to the name: a second login of the same user (a forgotten tab,
a script) is a second client.  It gets 409 like a second user, and its heartbeats do
not keep the lease alive; a takeover moves the lease to it.
"""

from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass
from typing import Any


class Refused(Exception):
    """A command the supervisor will not carry out (HTTP status, stable code, words)."""

    def __init__(self, status: int, code: str, message: str, **extra: Any) -> None:
        super().__init__(message)
        self.status = status
        self.code = code
        self.message = message
        self.extra = extra


@dataclass
class Lease:
    holder: str
    role: str
    acquired_s: float
    last_heartbeat_s: float
    #: the holder's login (never published: ``as_dict`` gives its ``login_tag`` only)
    login: str = ""
    #: the longest time between two heartbeats of this lease (from its acquisition), s
    #: of simulated time: how near it came to lapsing
    heartbeat_gap_max_s: float = 0.0


class LeaseBook:
    def __init__(self, timeout_s: float) -> None:
        self.timeout_s = float(timeout_s)
        self.lease: Lease | None = None

    @property
    def holder(self) -> str | None:
        return self.lease.holder if self.lease else None

    def acquire(
        self, user: str, role: str, takeover: bool, now_s: float, login: str = ""
    ) -> str | None:
        """Take the lease; returns the previous holder's name on a takeover, else None."""
        cur = self.lease
        if role == "admin" and not takeover and cur is None:
            # CONTRACT.md: the lease is the clinician's and the service engineer's; an
            # admin takes it only by an explicit takeover (audited as one); a lease held
            # by another is 409 below, as for anyone
            raise Refused(
                403,
                "forbidden",
                'an admin takes control only by a takeover ({"takeover": true})',
            )
        if cur is None or (cur.holder == user and cur.login == login):
            if cur is None:
                self.lease = Lease(user, role, now_s, now_s, login)
            else:  # the same login again: a heartbeat
                self.heartbeat(user, now_s, login)
            return None
        if not takeover:
            who = "another login of " + user if cur.holder == user else cur.holder
            raise Refused(
                409,
                "lease_held",
                f"{who} ({cur.role}) is in control; ask them to release, "
                f"or take over (admin or {cur.role})",
                holder=cur.holder,
            )
        if role != "admin" and role != cur.role:
            raise Refused(
                403,
                "forbidden",
                f"a takeover from {cur.holder} ({cur.role}) needs the role admin or {cur.role}",
                holder=cur.holder,
            )
        self.lease = Lease(user, role, now_s, now_s, login)
        return cur.holder

    def require(self, user: str, login: str = "") -> Lease:
        if self.lease is None:
            raise Refused(409, "lease_required", "take control first (POST /control/acquire)")
        if self.lease.holder != user:
            raise Refused(
                409,
                "lease_required",
                f"{self.lease.holder} is in control, not {user}",
                holder=self.lease.holder,
            )
        if self.lease.login != login:
            raise Refused(
                409,
                "lease_required",
                f"another login of {user} is in control, not this one; take over to move "
                "the lease here",
                holder=self.lease.holder,
            )
        return self.lease

    def heartbeat(self, user: str, now_s: float, login: str = "") -> None:
        lease = self.require(user, login)
        gap = now_s - lease.last_heartbeat_s
        lease.heartbeat_gap_max_s = max(lease.heartbeat_gap_max_s, gap)
        # two ways in (HTTP, the socket) may hand heartbeats over out of order
        lease.last_heartbeat_s = max(lease.last_heartbeat_s, now_s)

    def release(self, user: str, login: str = "") -> None:
        self.require(user, login)
        self.lease = None

    def deadline_s(self) -> float | None:
        return None if self.lease is None else self.lease.last_heartbeat_s + self.timeout_s

    #: simulated time is a sum of chunk lengths: after hours a chunk meant to end on the
    #: deadline ends an ulp or two short of it (seen in 28 % of lapses at 40 000 s); a
    #: nanosecond's slack keeps the lapse on that tick, not the next one, 0.5 ms late
    STALE_SLACK_S = 1e-9

    def stale(self, now_s: float) -> bool:
        d = self.deadline_s()
        return d is not None and now_s >= d - self.STALE_SLACK_S

    def as_dict(self, now_s: float) -> dict[str, Any] | None:
        if self.lease is None:
            return None
        d = asdict(self.lease)
        # a login's id is the holder's own, not for every observer: its tag only, by
        # which the web process tells the holding login from another of the same user
        d["login_tag"] = login_tag(d.pop("login"))
        d["heartbeat_age_s"] = max(0.0, now_s - self.lease.last_heartbeat_s)
        d["timeout_s"] = self.timeout_s
        return d


def login_tag(login: str) -> str:
    """A published stand-in for a login's id (the lease's ``login_tag``): its SHA-256,
    cut to 16 hex digits.  The id itself (a random ``sid``) stays with its holder."""
    return hashlib.sha256(b"mns-lease-login:" + login.encode()).hexdigest()[:16]
