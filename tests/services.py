"""The whole pipeline's services in this process, on the test router, for integration tests: the
real 3D worker, source, fusion and mapper instances and coordinator (the API is the test's)."""

from __future__ import annotations

from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path

from services.coordinator.main import CoordinatorService
from services.detector3d.main import Detector3DService
from services.fusion.main import FusionService
from services.mapper.main import MapperService
from services.source.main import SourceService

# the delivery's waits, short: the end-of-stream again every 0.5 s, a re-send round after 1 s quiet
FAST = {"eos_interval": 0.5, "resend_wait": 1.0, "resend_rounds": 3, "map_timeout": 30.0}


@dataclass
class Services:
    data: Path                                   # the source's data root
    worker: Detector3DService
    source: SourceService
    fusions: dict[str, FusionService]
    mappers: dict[str, MapperService]
    coordinator: CoordinatorService | None


def start_services(stack: ExitStack, bus_config, tmp_path: Path, fusions=("fusion-a", "fusion-b"),
                   mappers=("mapper-a", "mapper-b"), shared_state: bool = True, coordinator: bool = True,
                   mapper_grace: float = 5.0, fusion_settings: dict | None = None, **coordinator_settings) -> Services:
    """Start the services (each closed by ``stack``): the ``fusions`` and ``mappers`` instances by
    id, the mappers' state in ``<tmp>/mapper/{instance}`` (``shared_state``: one folder they share,
    so a taker-over reads a lost one's map; else a folder each of their own; ``mapper_grace``: the
    mappers' wait for missing frames after end-of-stream; ``fusion_settings``: the fusions' own, as
    ``fusion_threads=1``), and the coordinator
    with :data:`FAST` waits and ``coordinator_settings`` (by default: 8 active jobs, owners lost
    after 1 s)."""
    def keep(service):
        stack.callback(service.close)
        return service

    data = tmp_path / "data"
    data.mkdir(exist_ok=True)
    state = tmp_path / "mapper" if shared_state else tmp_path / "own"
    worker = keep(Detector3DService(bus=bus_config, instance="d3"))
    source = keep(SourceService(bus=bus_config, data_root=data, instance="src"))
    fusion = {i: keep(FusionService(bus=bus_config, instance=i, **{"branch_deadline": 30.0, **(fusion_settings or {})}))
              for i in fusions}
    mapper = {i: keep(MapperService(bus=bus_config, instance=i, mapper_grace=mapper_grace,
                                    state_dir=str(state / "{instance}") if shared_state else str(state / i)))
              for i in mappers}
    settings = {"job_stall_timeout": 5.0, "map_query_timeout": 2.0, "jobs_max_active": 8, "jobs_owner_lost": 1.0,
                **coordinator_settings}
    coordinating = keep(CoordinatorService(bus=bus_config, delivery=FAST, **settings)) if coordinator else None
    return Services(data, worker, source, fusion, mapper, coordinating)
