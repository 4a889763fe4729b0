"""Bus access control on a real zenoh router that runs the shipped configuration
(deploy/zenoh/router.json5: user/password authentication, access control with default deny), on a
free loopback port with freshly generated passwords: sessions without the right credentials
cannot connect; the mapper, authenticated as its role and handed a job by the coordinator role on
its owner key, builds the job's map from fused frames a fusion-role session publishes; a session
authenticated as another role (a detector worker, the API, the source, a bridge) can connect,
but its fused frames, end-of-stream controls and hand-overs never reach the mapper, while the
same messages from the roles that own those keys (fusion, the coordinator), sent right after, do;
a live job ends only by its own bridge's end-of-stream."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from fusemap.runtime.access import ROLES, write_credentials
from fusemap.runtime.bus import BusConfig, open_router, open_session, payload_bytes, publish, wait_for
from fusemap.runtime.ownership import NotHandedOver, hand_over
from fusemap.runtime.settings import ServiceSettings, SettingsError
from proto import Control, JobCommand, JobReply, keys
from services.coordinator.main import CoordinatorService
from services.mapper.main import MapperService
from tests.conftest import free_port, session_factory
from tests.owners import give, tell
from tests.waiting import assert_stays
from tests.integration.test_mapper_service import _fused, _snapshot

ROUTER_CONFIG = Path(__file__).resolve().parents[2] / "deploy" / "zenoh" / "router.json5"
SETTLE = 1.5           # seconds a dropped put is given to arrive anyway (and must not)


@pytest.fixture
def secured(tmp_path):
    """(endpoint, passwords, folder): a router with the shipped configuration, listening on a free
    loopback port, that knows the passwords just written to ``folder``."""
    folder = tmp_path / "secrets"
    passwords = write_credentials(folder)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_router([endpoint], config_file=str(ROUTER_CONFIG), users_file=str(folder / "users.txt"))
    yield endpoint, passwords, folder
    router.close()


@pytest.fixture
def login(secured):
    """A factory of sessions authenticated as a role; every session is closed at the end."""
    endpoint, passwords, _ = secured
    with session_factory() as make:
        yield lambda role, password=None: make(BusConfig(connect=[endpoint], user=role,
                                                         password=password or passwords[role]))


def as_role(secured, role: str) -> BusConfig:
    endpoint, passwords, _ = secured
    return BusConfig(connect=[endpoint], user=role, password=passwords[role])


def test_sessions_without_the_right_credentials_cannot_connect(secured):
    endpoint, passwords, _ = secured
    attempts = {"no credentials": BusConfig(connect=[endpoint]),
                "a wrong password": BusConfig(connect=[endpoint], user="mapper", password=passwords["source"]),
                "an unknown user": BusConfig(connect=[endpoint], user="intruder", password="guess")}
    for what, config in attempts.items():
        t0 = time.monotonic()
        with pytest.raises(Exception, match="Unable to connect"):
            open_session(config).close()
        assert time.monotonic() - t0 < 10, what
    s = open_session(as_role(secured, "mapper"))          # the right ones do
    s.close()


def test_only_the_roles_that_own_a_key_reach_the_mapper(secured, login, tmp_path):
    mapper = MapperService(state_dir=tmp_path / "maps", mapper_grace=30, bus=as_role(secured, "mapper"), instance="m1")
    try:
        fusion, source, api, detector = login("fusion"), login("source"), login("api"), login("detector2d")
        coordinator = login("coordinator")
        # only the coordinator hands a job over: anyone else's query on the owner key is dropped
        for role, session in (("api", api), ("detector2d", detector), ("bridge", login("bridge"))):
            with pytest.raises(NotHandedOver, match="did not answer"):
                hand_over(session, "mapper", "m1", Control("forged", "start", owners={"mapper": "m1"}), 1.0)
        assert mapper.maps == {}
        give(coordinator, mapper, "job1", mode="3d")
        # the authorised flow: fused frames from the fusion role are integrated (the first put is
        # repeated until the router has learned the mapper's subscriber)
        assert wait_for(lambda: fusion.put(keys.fused("job1"), _fused("job1", 0)) or
                        mapper.metrics.get("frames_integrated_total") >= 1, 10, interval=0.3)
        assert mapper.metrics.get("frames_integrated_total") == 1
        fusion.put(keys.fused("job1"), _fused("job1", 1))
        assert wait_for(lambda: mapper.metrics.get("frames_integrated_total") == 2, 10)
        assert _snapshot(api, "job1").frames == 2                   # the API role reads the map

        # another role's puts on keys it does not own: dropped by the router
        detector.put(keys.fused("job1"), _fused("job1", 2))
        detector.put(keys.fused("forged"), _fused("forged", 0))
        detector.put(keys.lifecycle("job1"), Control("job1", "end-of-stream", frames=2).encode())
        detector.put(keys.lifecycle("forged"), Control("forged", "end-of-stream", frames=0).encode())
        detector.put(keys.lifecycle("forged"), Control("forged", "start").encode())
        api.put(keys.fused("forged2"), _fused("forged2", 0))        # the API sends neither controls nor fused frames
        api.put(keys.lifecycle("job1"), Control("job1", "end-of-stream", frames=2).encode())
        source.put(keys.lifecycle("job1"), Control("job1", "end-of-stream", frames=2).encode())   # the coordinator's
        # what is tested is that nothing arrives: a dropped put leaves no trace to wait for, so the
        # mapper is watched for SETTLE seconds and must not change
        assert_stays(lambda: mapper.metrics.get("frames_integrated_total") == 2 and set(mapper.maps) == {"job1"}
                     and "job1" not in mapper.expected and not mapper.maps["job1"].complete
                     and mapper.metrics.get("bad_messages_total", key="fused") == 0, SETTLE,
                     what=lambda: f"the mapper untouched by the forged puts (integrated "
                                  f"{mapper.metrics.get('frames_integrated_total')}, maps {sorted(mapper.maps)}, "
                                  f"expected {sorted(mapper.expected)})")

        # the same messages from the roles that own the keys, right after, arrive
        fusion.put(keys.fused("job1"), _fused("job1", 2))
        assert wait_for(lambda: mapper.metrics.get("frames_integrated_total") == 3, 10)
        coordinator.put(keys.lifecycle("job1"), Control("job1", "end-of-stream", frames=3).encode())
        assert wait_for(lambda: mapper.maps["job1"].complete, 10)
        snap = _snapshot(api, "job1")
        assert snap.complete and snap.frames == 3 and set(mapper.maps) == {"job1"}
    finally:
        mapper.close()


def test_a_role_reads_and_asks_only_what_it_owns(secured, login, tmp_path):
    mapper = MapperService(state_dir=tmp_path / "maps", mapper_grace=30, bus=as_role(secured, "mapper"), instance="m1")
    try:
        fusion, api, detector = login("fusion"), login("api"), login("detector3d")
        coordinator = login("coordinator")
        seen = {"coordinator": [], "api": [], "detector3d": []}
        coordinator.declare_subscriber(keys.ALL_JOB_FUSED, lambda s: seen["coordinator"].append(str(s.key_expr)))
        api.declare_subscriber(keys.ALL_JOB_FUSED, lambda s: seen["api"].append(str(s.key_expr)))
        detector.declare_subscriber(keys.ALL_JOB_FUSED, lambda s: seen["detector3d"].append(str(s.key_expr)))
        assert wait_for(lambda: fusion.put(keys.fused("job1"), _fused("job1", 0)) or seen["coordinator"], 10,
                        interval=0.3)
        # the others' subscriptions get nothing (the API reads no frame traffic): a message the
        # router withholds leaves no trace to wait for, so they are watched for SETTLE seconds
        assert_stays(lambda: seen["detector3d"] == [] and seen["api"] == [], SETTLE,
                     what=lambda: f"no fused frame for the detector nor the API: {seen}")

        # the API's one wildcard get of every service's metrics reaches the mapper's queryable
        replies = []
        assert wait_for(lambda: replies.extend(r for r in api.get(keys.ALL_METRICS, timeout=3) if r.ok) or replies, 10)
        assert [str(r.ok.key_expr) for r in replies] == [keys.metrics("mapper", "m1")]
        assert 'fusemap_maps{instance="m1",service="mapper"}' in payload_bytes(replies[0].ok).decode()
        # a detector may not query the map, nor the metrics
        assert [r for r in detector.get(keys.map_("job1"), timeout=2) if r.ok] == []
        assert [r for r in detector.get(keys.ALL_METRICS, timeout=2) if r.ok] == []
        # liveliness: the API sees the mapper alive, the detector does not
        assert [str(r.ok.key_expr) for r in api.liveliness().get(keys.alive_of("mapper"), timeout=2) if r.ok] == \
            [keys.alive("mapper", "m1")]
        assert [r for r in detector.liveliness().get(keys.alive_of("mapper"), timeout=2) if r.ok] == []
    finally:
        mapper.close()


def test_the_health_check_runs_with_the_services_credentials_from_the_settings(secured, tmp_path):
    from fusemap.runtime.health import alive

    endpoint, _, folder = secured
    mapper = MapperService(state_dir=tmp_path / "maps", bus=as_role(secured, "mapper"), instance="m1")
    try:
        own = ServiceSettings(zenoh_connect=endpoint, zenoh_user="mapper", zenoh_password_file=folder / "mapper.password",
                              instance="m1")
        assert own.bus().user == "mapper" and own.bus().password == (folder / "mapper.password").read_text().strip()
        assert wait_for(lambda: alive("mapper", own), 10, interval=0.5)
        other = ServiceSettings(zenoh_connect=endpoint, zenoh_user="detector2d",
                                zenoh_password_file=folder / "detector2d.password", instance="m1")
        assert not alive("mapper", other)                           # it may not see the mapper's token
        wrong = ServiceSettings(zenoh_connect=endpoint, zenoh_user="mapper",
                                zenoh_password_file=folder / "source.password", instance="m1")
        with pytest.raises(Exception, match="Unable to connect"):
            alive("mapper", wrong)
    finally:
        mapper.close()


def test_every_role_of_the_router_config_has_a_password_file(secured):
    _, passwords, folder = secured
    assert set(passwords) == set(ROLES)
    lines = (folder / "users.txt").read_text().splitlines()
    assert sorted(line.split(":", 1)[0] for line in lines) == sorted(ROLES)
    for role in ROLES:
        assert (folder / f"{role}.password").read_text().strip() == passwords[role]
    with pytest.raises(SettingsError, match="FUSEMAP_ZENOH_PASSWORD_FILE"):
        ServiceSettings(zenoh_user="mapper").bus()


def test_only_the_coordinator_cancels_or_deletes_a_job(secured, login, tmp_path):
    """Issue 30: a bridge's session could cancel any job and delete a completed job's map. Cancel
    travels on a job's `lifecycle` key and delete on the mapper's owner key, both of which only the
    coordinator role may use (the router drops anyone else's); the mapper reads no delete on
    `lifecycle` and not the `control` key a bridge may use (the coordinator alone does, and takes
    there only a live job's end-of-stream with its token)."""
    mapper = MapperService(state_dir=tmp_path / "maps", mapper_grace=30, bus=as_role(secured, "mapper"), instance="m1")
    try:
        fusion, bridge, coordinator = login("fusion"), login("bridge"), login("coordinator")
        give(coordinator, mapper, "job1", mode="3d")
        assert wait_for(lambda: fusion.put(keys.fused("job1"), _fused("job1", 0)) or mapper.maps["job1"].frames, 10,
                        interval=0.3)
        bridge.put(keys.lifecycle("job1"), Control("job1", "delete").encode())      # dropped by the router
        bridge.put(keys.control("job1"), Control("job1", "delete").encode())        # the mapper does not read it
        with pytest.raises(NotHandedOver, match="did not answer"):                   # dropped by the router
            hand_over(bridge, "mapper", "m1", Control("job1", "delete"), 1.0)
        coordinator.put(keys.lifecycle("job1"), Control("job1", "delete").encode())  # not read there either
        assert_stays(lambda: "job1" in mapper.maps, SETTLE, what="job1's map kept despite the deletes")
        assert tell(coordinator, mapper, "job1", "delete").action == "delete"        # its owner's delete
        assert "job1" not in mapper.maps and not mapper.job_keys.has("job1")
    finally:
        mapper.close()


def _create_live(api, mode: str = "3d") -> dict:
    """A live job made as the API makes it (a JobCommand to the coordinator): its record, with
    the bridge token only its creator is given."""
    replies = []
    assert wait_for(lambda: replies.extend(r for r in api.get(keys.COORDINATOR_JOBS, timeout=5, payload=JobCommand(
        "create", source="live", mode=mode).encode()) if r.ok) or replies, 10)
    (record,) = JobReply.decode(payload_bytes(replies[0].ok)).jobs
    return record


def test_only_its_own_bridge_ends_a_live_job(secured, login, tmp_path):
    """Issue 30, failure 1 and per-job authority: any bridge session could end any job with one
    end-of-stream on its control key (and a forged count made a truncated map). Now a job's
    control key is read by the coordinator alone: a live job's end-of-stream counts only with the
    job's bridge token (handed out once, to the job's creator) and a frame count that covers every
    frame already fused; anything else is refused, counted and logged. The mapper hears an
    end-of-stream only from the coordinator, on the job's lifecycle key."""
    coordinator = CoordinatorService(bus=as_role(secured, "coordinator"), jobs_state_dir=tmp_path / "jobs",
                                     delivery={"live_poll": 0.2})
    mapper = MapperService(state_dir=tmp_path / "maps", mapper_grace=1.0, bus=as_role(secured, "mapper"),
                           instance="m1")
    try:
        api, fusion, owner, other = login("api"), login("fusion"), login("bridge"), login("bridge")
        record = _create_live(api)
        job, token = record["id"], record["bridge_token"]
        assert len(token) >= 32 and "bridge_token" not in coordinator.run(JobCommand("get", job)).jobs[0]
        assert wait_for(lambda: fusion.put(keys.fused(job), _fused(job, 0)) or job in mapper.maps, 10, interval=0.3)
        for seq in (1, 2, 3):
            fusion.put(keys.fused(job), _fused(job, seq))
        assert wait_for(lambda: mapper.maps[job].frames == 4, 10)

        def refused(reason):
            return coordinator.metrics.get("controls_refused_total", reason=reason)

        other.put(keys.control(job), Control(job, "end-of-stream", frames=2).encode())                  # no token
        other.put(keys.control(job), Control(job, "end-of-stream", frames=2, token="x" * 32).encode())  # not its token
        other.put(keys.lifecycle(job), Control(job, "end-of-stream", frames=2).encode())   # dropped by the router
        owner.put(keys.control(job), Control(job, "end-of-stream", frames=2, token=token).encode())  # seq 3 is fused
        assert wait_for(lambda: refused("token") == 2 and refused("count") == 1, 10)
        assert_stays(lambda: job not in mapper.expected and coordinator.coordinator.get(job).state == "running",
                     SETTLE, what="the live job running, the mapper told no end-of-stream")

        owner.put(keys.control(job), Control(job, "end-of-stream", frames=4, token=token).encode())
        assert wait_for(lambda: coordinator.coordinator.get(job).ended, 15)
        done = coordinator.coordinator.get(job)
        assert (done.state, done.frames_integrated, done.error) == ("completed", 4, None)
        assert mapper.maps[job].complete
    finally:
        mapper.close()
        coordinator.close()


def test_a_bridge_puts_no_frame_into_a_job_it_does_not_own(secured, login, tmp_path):
    """Per-job authority on frames: a bridge session may put frames for any job id, but fusion
    fuses only those that carry the job's token (its SHA-256 comes with the job's hand-over; a job
    created while no fusion was up is handed to the first that comes); another's are dropped and
    counted, with no FrameError that would fail the owner's frame of that seq."""
    from fusemap.sim.world import World
    from fusemap.runtime.bridge import LiveBridge
    from fusemap.runtime.wire import frame_message
    from services.fusion.main import FusionService

    coordinator = CoordinatorService(bus=as_role(secured, "coordinator"), jobs_state_dir=tmp_path / "jobs")
    fusion = None
    try:
        api, owner, other = login("api"), login("bridge"), login("bridge")
        before = _create_live(api)                              # fusion is not up: nobody owns it yet
        assert before["owners"] == {}
        fusion = FusionService(bus=as_role(secured, "fusion"), instance="f1", branch_deadline=0.2)
        assert wait_for(lambda: before["id"] in fusion.job_settings, 10)      # handed over once fusion is up
        after = _create_live(api)
        assert after["owners"] == {"fusion": "f1"} and after["id"] in fusion.job_settings
        frame = next(iter(World.build("miniroom:1", 0, "day").frames(1, 32, 24)))
        for n, record in enumerate((before, after), start=1):
            job = record["id"]
            for token in ("", "x" * 43):                        # none, and not the job's
                publish(other, keys.frames(job), frame_message(job, frame, token=token).encode())
            LiveBridge(owner, job, record["bridge_token"]).send(frame_message(job, frame))
            assert wait_for(lambda: fusion.metrics.get("frames_refused_total") == 2 * n
                            and fusion.metrics.get("frames_received_total") == n, 15), (
                fusion.metrics.get("frames_refused_total"), fusion.metrics.get("frames_received_total"))
    finally:
        if fusion is not None:
            fusion.close()
        coordinator.close()
