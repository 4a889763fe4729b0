"""The dependencies the routes share: settings, the coordinator's and the mapper's clients, who
is alive, the bus session, the metrics, and the bearer-token check for requests that change state.

Everything lives on ``app.state``, set by :func:`services.api.app.create_app` and its lifespan.
"""

from __future__ import annotations

import hmac
from dataclasses import dataclass
from typing import Annotated, Any

from fastapi import Depends, Request, Security
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from fusemap.runtime.liveness import LivenessTracker, track_services, track_workers
from fusemap.runtime.metrics import Metrics
from fusemap.runtime.settings import ApiSettings
from proto import keys
from services.api.errors import Unauthorised
from services.api.coordinator_client import CoordinatorClient
from services.api.maps import MapReader


def parse_supervisor(key: str) -> tuple[str, str]:
    """("supervisor", instance) of a supervisor's liveliness key; ValueError for any other key."""
    parts = str(key).split("/")
    if len(parts) != 3 or parts[:2] != [keys.PREFIX, "supervisor"]:
        raise ValueError(f"not a supervisor key: {key!r}")
    return "supervisor", keys.check_id("instance id", parts[2])


@dataclass
class Liveness:
    """Who is alive on the bus, by liveliness token (a busy service still holds its token, a dead
    one does not): the instances of every service, the detector workers, and the stack
    supervisors (``fusemap up``'s, :func:`proto.keys.supervisor`)."""

    services: LivenessTracker
    workers: LivenessTracker
    supervisors: LivenessTracker | None = None

    @classmethod
    def track(cls, session) -> "Liveness":
        return cls(track_services(session), track_workers(session),
                   LivenessTracker(session, keys.ALL_SUPERVISORS, parse_supervisor))

    def supervisor_ids(self) -> list[str]:
        """The live supervisors' instance ids."""
        return self.supervisors.ids() if self.supervisors is not None else []

    def worker_counts(self) -> dict[str, int]:
        """How many workers of each kind are alive (every kind, zero included)."""
        return self.workers.counts(keys.WORKER_KINDS)

    def close(self) -> None:
        self.services.close()
        self.workers.close()
        if self.supervisors is not None:
            self.supervisors.close()


def get_settings(request: Request) -> ApiSettings:
    return request.app.state.settings


def get_jobs(request: Request) -> CoordinatorClient:
    return request.app.state.jobs


def get_maps(request: Request) -> MapReader:
    return request.app.state.maps


def get_liveness(request: Request) -> Liveness:
    return request.app.state.liveness


def get_session(request: Request) -> Any:
    """The API's zenoh session."""
    return request.app.state.session


def get_metrics(request: Request) -> Metrics:
    return request.app.state.metrics


SettingsDep = Annotated[ApiSettings, Depends(get_settings)]
JobsDep = Annotated[CoordinatorClient, Depends(get_jobs)]
MapsDep = Annotated[MapReader, Depends(get_maps)]
LivenessDep = Annotated[Liveness, Depends(get_liveness)]
SessionDep = Annotated[Any, Depends(get_session)]
MetricsDep = Annotated[Metrics, Depends(get_metrics)]


def token_matches(authorization: str | None, token: str) -> bool:
    """Whether an Authorization header carries ``Bearer <token>``: the scheme in any case (HTTP
    auth schemes are case-insensitive), one space, the token compared in constant time."""
    scheme, _, credentials = (authorization or "").partition(" ")
    same = hmac.compare_digest(credentials.encode("utf-8"), token.encode("utf-8"))
    return scheme.lower() == "bearer" and same


# The OpenAPI security scheme of the routes that change state (the Authorize button of /docs).
# It only documents the header: require_token reads and checks it itself, exactly.
bearer = HTTPBearer(auto_error=False, scheme_name="bearer",
                    description="`Authorization: Bearer <token>` with the API's token (FUSEMAP_API_TOKEN); "
                                "needed by requests that change state when the API has a token")


def require_token(request: Request, settings: SettingsDep,
                  _: Annotated[HTTPAuthorizationCredentials | None, Security(bearer)] = None) -> None:
    """With a token configured, a request without ``Authorization: Bearer <token>`` (that exact
    header, compared in constant time) is Unauthorised."""
    if settings.api_token and not token_matches(request.headers.get("authorization"), settings.api_token):
        raise Unauthorised()
