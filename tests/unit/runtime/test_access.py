"""The bus roles and the router configuration built from them (fusemap/runtime/access.py): the
committed deploy/zenoh/router.json5 and the k8s ConfigMap are what the roles generate, the
development credentials are the marked ones, docker-compose.yml gives each service its role and
its own password secret, the local stack finds the same files on the host, and the settings
refuse half-given or unreadable credentials naming the variable."""

from __future__ import annotations

import stat
from pathlib import Path

import pytest
import yaml

from fusemap.runtime import access as A
from fusemap.runtime.compose import load
from fusemap.runtime.settings import ServiceSettings, SettingsError

REPO = Path(__file__).resolve().parents[3]
ROUTER_JSON5 = REPO / "deploy" / "zenoh" / "router.json5"
DEV = REPO / "deploy" / "zenoh" / "dev"
COMPOSE = REPO / "docker-compose.yml"
SERVICES = ("detector2d", "detector3d", "fusion", "mapper", "source", "coordinator", "api")


def test_the_committed_router_config_is_what_the_roles_generate():
    assert ROUTER_JSON5.read_text() == A.router_config_text(), \
        "deploy/zenoh/router.json5 is stale: run python -m fusemap.runtime.access router-config deploy/zenoh/router.json5"
    zenoh = pytest.importorskip("zenoh")
    zenoh.Config.from_file(str(ROUTER_JSON5))                     # zenoh itself reads it
    config = A.read_router_config(ROUTER_JSON5)
    acl = config["access_control"]
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert config["transport"]["auth"]["usrpwd"] == {"dictionary_file": A.USERS_FILE}
    assert [s["id"] for s in acl["subjects"]] == list(A.ROLES) and all(s["usernames"] == [s["id"]] for s in acl["subjects"])
    ids = [r["id"] for r in acl["rules"]]
    assert len(ids) == len(set(ids)) and all(r["permission"] == "allow" for r in acl["rules"])
    assert sorted(i for p in acl["policies"] for i in p["rules"]) == sorted(ids)


def test_the_rights_of_each_role():
    R = A.ROLES
    # who may publish what the mapper takes in: fused frames only fusion (and admin); the controls
    # the services obey (end-of-stream, cancel) only the coordinator, on the lifecycle key; a
    # bridge's end-of-stream goes on the control key, which only the coordinator reads; a job is
    # handed to (and taken from) fusion and mapper instances on their owner keys, which only the
    # coordinator may ask and each service answers for its own instances only
    putters = {k: sorted(n for n, r in R.items() if k in r.put) for k in (A.FUSED, A.CONTROL, A.FRAMES, A.MAP_UPDATES)}
    assert putters == {A.FUSED: ["fusion"], A.CONTROL: ["bridge"], A.FRAMES: ["bridge", "source"],
                       A.MAP_UPDATES: ["mapper"]}
    assert sorted(n for n, r in R.items() if A.LIFECYCLE in r.put) == ["coordinator"]
    assert sorted(n for n, r in R.items() if A.CONTROL in r.subscribe) == ["coordinator"]
    assert sorted(n for n, r in R.items() if A.LIFECYCLE in r.subscribe) == ["mapper", "source"]
    assert sorted(n for n, r in R.items() if A.OWNERS in r.query) == ["coordinator"]
    assert R["fusion"].answer[1:] == ("fusemap/owners/fusion/*",)
    assert R["mapper"].answer[1:] == (A.MAP, "fusemap/owners/mapper/*")
    assert A.COORDINATOR_JOBS not in R["fusion"].query         # fusion learns a job's settings from its hand-over
    assert A.FRAMES not in R["bridge"].subscribe            # no bridge reads another's frames
    assert "fusemap/**" in R["admin"].put
    for kind in ("detector2d", "detector3d"):
        assert R[kind].put == () and R[kind].subscribe == () and R[kind].query == ()
        assert R[kind].answer == (f"fusemap/metrics/{kind}/*", f"fusemap/workers/{kind}/*/infer")
    for name in SERVICES:                                         # every service: token, metrics, health check
        assert f"fusemap/alive/{name}/*" in R[name].token and f"fusemap/alive/{name}/*" in R[name].watch
        assert A.ALL_METRICS in R[name].answer_wildcards
    rules = {r["id"]: r for r in R["mapper"].rules()}
    assert rules["mapper-receive"] == {"id": "mapper-receive", "permission": "allow", "flows": ["egress"],
                                       "messages": ["put"], "key_exprs": [A.FUSED, A.LIFECYCLE]}
    assert rules["mapper-answer"]["messages"] == ["declare_queryable", "reply"]


def test_the_bridge_role_reads_the_ros2_topics_of_the_types_the_ros2_bridge_decodes_and_no_other():
    """rmw_zenoh's topic keys are ``<domain>/<topic>/<DDS type>/<hash>`` (fusemap.runtime.ros2):
    the bridge role may subscribe to those of the bridge's types, in any domain and under any
    topic and hash, and to nothing else outside fusemap/** (no other type, no liveliness token)."""
    zenoh = pytest.importorskip("zenoh")
    from fusemap.runtime.ros2 import TYPES, topic_key

    bridge = A.ROLES["bridge"]
    assert set(bridge.subscribe) == {A.FUSED, A.MAP_UPDATES, A.ERRORS, *A.ROS2_TOPICS}
    assert A.ROS2_TOPICS == tuple(topic_key(0, "/x", t).replace("0/x/", "*/**/", 1) for t in TYPES)
    for role in A.ROLES.values():                                 # no one else reads or writes ROS 2 keys
        if role.name not in ("bridge",):
            assert not set(A.ROS2_TOPICS) & {*role.put, *role.subscribe, *role.query, *role.answer}, role.name
    assert not set(A.ROS2_TOPICS) & set(bridge.put)               # it reads the robot's topics, never writes them

    def allowed(key: str) -> bool:
        return any(zenoh.KeyExpr(rule).includes(zenoh.KeyExpr(key)) for rule in bridge.subscribe)

    for t in TYPES:
        for domain, topic in ((0, "/camera/color/image_raw"), (42, "/robot1/camera/depth/image_rect_raw"), (7, "/tf")):
            assert allowed(topic_key(domain, topic, t))                                   # the bridge's wildcard hash
            assert allowed(topic_key(domain, topic, t, "RIHS01_" + "ab" * 32))            # a publisher's key
    assert not allowed(topic_key(0, "/chatter", "std_msgs/msg/String"))
    assert allowed(topic_key(0, "/camera/color/image_raw/compressed", "sensor_msgs/msg/CompressedImage"))
    assert not allowed(topic_key(0, "/points", "sensor_msgs/msg/PointCloud2"))
    assert not allowed("@ros2_lv/0/aac3178e/0/10/MP/%/%/talker/%camera%color%image_raw/"
                       "sensor_msgs::msg::dds_::Image_/RIHS01_00/::,7:,:,:,,")
    assert not allowed("fusemap/jobs/j1/frames")
    # the ROS 2 bridge service: its liveliness token, metrics queryable and health check
    assert bridge.token == ("fusemap/alive/ros2bridge/*",) and bridge.watch[0] == "fusemap/alive/ros2bridge/*"
    assert bridge.answer == ("fusemap/metrics/ros2bridge/*",) and bridge.answer_wildcards == (A.ALL_METRICS,)


def test_the_bridge_role_reads_tf_static_s_publisher_caches_and_tokens_and_no_other_topic_s():
    """/tf_static is TRANSIENT_LOCAL: rmw_zenoh publishes it with an AdvancedPublisher (a cache,
    a liveliness token ``<key>/@adv/pub/<zid>/<eid>/_``), the bridge reads it with an
    AdvancedSubscriber: a query of ``<key>/@adv/**`` and of each late publisher's token key, the
    caches' replies on the topic's own keys, and a liveliness subscription of ``<key>/@adv/pub/**``.
    The bridge role may do exactly that, on /tf_static alone (``@adv`` is a verbatim chunk: no
    other rule's wildcard reaches it)."""
    zenoh = pytest.importorskip("zenoh")
    from fusemap.runtime.ros2 import TF, topic_key

    bridge = A.ROLES["bridge"]
    key = topic_key(0, "/tf_static", TF)                          # what the bridge subscribes to
    publisher = topic_key(0, "/tf_static", TF, "RIHS01_" + "ab" * 32)
    token = f"{publisher}/@adv/pub/{'1f' * 16}/7/_"               # an AdvancedPublisher's token and queryable

    def may(right: tuple[str, ...], k: str) -> bool:
        return any(zenoh.KeyExpr(rule).includes(zenoh.KeyExpr(k)) for rule in right)

    assert bridge.query == (A.MAP, A.TF_STATIC_HISTORY) and bridge.sample_replies == (A.TF_STATIC,)
    assert bridge.watch == ("fusemap/alive/ros2bridge/*", A.TF_STATIC_PUBLISHERS)
    assert may(bridge.query, f"{key}/@adv/**") and may(bridge.query, token)       # history, a late publisher's
    assert may(bridge.sample_replies, publisher) and may(bridge.watch, f"{key}/@adv/pub/**") and may(bridge.watch, token)
    for other in ("/tf", "/camera/color/image_raw", "/robot1/tf_static"):           # no other topic's caches
        for t in (TF, "sensor_msgs/msg/Image"):
            k = topic_key(0, other, t)
            assert not may(bridge.query + bridge.watch, f"{k}/@adv/**") and not may(bridge.sample_replies, k)
    assert not may(bridge.query + bridge.watch, f"{topic_key(0, '/tf_static', 'std_msgs/msg/String')}/@adv/**")
    assert not may(bridge.subscribe, token) and not may(bridge.query, key)   # the ROS 2 topic rules reach no @adv key
    assert not any(r.sample_replies for r in A.ROLES.values() if r.name != "bridge")
    rules = {r["id"]: r for r in bridge.rules()}
    assert rules["bridge-sample-replies"] == {"id": "bridge-sample-replies", "permission": "allow", "flows": ["egress"],
                                              "messages": ["reply"], "key_exprs": [A.TF_STATIC]}


def test_the_development_credentials_are_the_marked_ones():
    for role in A.ROLES:
        assert A.read_password(DEV / f"{role}.password") == A.dev_password(role) and "insecure" in A.dev_password(role)
        assert A.password_of(role, DEV / "users.txt") == A.dev_password(role)
    assert sorted(line.split(":")[0] for line in (DEV / "users.txt").read_text().splitlines()) == sorted(A.ROLES)


def test_new_credentials_are_random_and_the_folder_private(tmp_path):
    a, b = A.write_credentials(tmp_path / "a"), A.write_credentials(tmp_path / "b")
    assert set(a) == set(A.ROLES) and all(a[r] != b[r] and len(a[r]) >= 40 and ":" not in a[r] for r in a)
    assert stat.S_IMODE((tmp_path / "a").stat().st_mode) == 0o700
    assert stat.S_IMODE((tmp_path / "a" / "users.txt").stat().st_mode) == 0o644
    assert A.main(["credentials", str(tmp_path / "c")]) == 0 and (tmp_path / "c" / "mapper.password").is_file()
    assert A.main(["router-config", str(tmp_path / "r.json5")]) == 0
    assert (tmp_path / "r.json5").read_text() == ROUTER_JSON5.read_text()


def test_compose_gives_each_service_its_role_and_its_own_password():
    raw = yaml.safe_load(COMPOSE.read_text())
    bridge = raw["services"]["ros2bridge"]                        # the ROS 2 bridge logs in as the bridge role
    assert bridge["environment"]["FUSEMAP_ZENOH_USER"] == "bridge"
    assert bridge["secrets"] == [{"source": "zenoh-bridge", "target": "zenoh-password"}]
    assert raw["secrets"]["zenoh-bridge"]["file"] == "${ZENOH_SECRETS_DIR:-./deploy/zenoh/dev}/bridge.password"
    for name in SERVICES:
        svc = raw["services"][name]
        assert svc["environment"]["FUSEMAP_ZENOH_USER"] == name and name in A.ROLES
        assert svc["environment"]["FUSEMAP_ZENOH_PASSWORD_FILE"] == "/run/secrets/zenoh-password"
        assert svc["secrets"] == [{"source": f"zenoh-{name}", "target": "zenoh-password"}]
        assert raw["secrets"][f"zenoh-{name}"]["file"] == "${ZENOH_SECRETS_DIR:-./deploy/zenoh/dev}/" + f"{name}.password"
    router = raw["services"]["router"]
    assert router["command"][:2] == ["--config", "/etc/zenoh/router.json5"]
    assert router["configs"] == [{"source": "zenoh-router", "target": "/etc/zenoh/router.json5"}]
    assert raw["configs"]["zenoh-router"]["file"] == "./deploy/zenoh/router.json5"
    assert router["secrets"] == [{"source": "zenoh-users", "target": "zenoh-users"}]
    assert A.CONTAINER_SECRETS + "zenoh-users" == A.USERS_FILE


def test_the_local_stack_finds_the_same_files_on_the_host(tmp_path):
    doc = load(COMPOSE)
    assert A.local_router_files(doc, REPO, {}) == (str(ROUTER_JSON5), str(DEV / "users.txt"))
    mine = A.local_router_files(doc, REPO, {A.SECRETS_DIR_VARIABLE: str(tmp_path)})
    assert mine == (str(ROUTER_JSON5), str(tmp_path / "users.txt"))
    svc = doc["services"]["mapper"]
    env = A.local_secret_env(svc["environment"], svc, doc, REPO, {})
    assert env["FUSEMAP_ZENOH_PASSWORD_FILE"] == str(DEV / "mapper.password")
    assert {k: v for k, v in env.items() if k != "FUSEMAP_ZENOH_PASSWORD_FILE"} == \
        {k: v for k, v in svc["environment"].items() if k != "FUSEMAP_ZENOH_PASSWORD_FILE"}
    assert A.local_router_files({"services": {"router": {"command": ["--listen", "tcp/0.0.0.0:7447"]}}}, REPO) == (None, None)


@pytest.mark.parametrize("value,environ,out", [
    ("${X:-./d}/u", {}, "./d/u"), ("${X:-./d}/u", {"X": ""}, "./d/u"), ("${X-./d}/u", {"X": ""}, "/u"),
    ("${X:-./d}/u", {"X": "/s"}, "/s/u"), ("${X}", {}, ""), ("plain", {}, "plain")])
def test_interpolate_as_compose_does(value, environ, out):
    assert A.interpolate(value, environ) == out


def test_the_settings_read_the_credentials_and_refuse_half_given_ones(tmp_path):
    pw = tmp_path / "pw"
    pw.write_text("s3cret:with-colon \nsecond line\n")
    bus = ServiceSettings(zenoh_user="mapper", zenoh_password_file=pw).bus()
    assert (bus.user, bus.password) == ("mapper", "s3cret:with-colon") and "s3cret" not in repr(bus)
    assert ServiceSettings().bus().user is None
    (tmp_path / "empty").write_text("\n")
    bad = {"FUSEMAP_ZENOH_PASSWORD_FILE is not": dict(zenoh_user="mapper"),
           "FUSEMAP_ZENOH_USER is not": dict(zenoh_password_file=pw),
           "FUSEMAP_ZENOH_PASSWORD_FILE='.*nope'": dict(zenoh_user="mapper", zenoh_password_file=tmp_path / "nope"),
           "holds no password": dict(zenoh_user="mapper", zenoh_password_file=tmp_path / "empty"),
           "FUSEMAP_ZENOH_USER='a:b'": dict(zenoh_user="a:b", zenoh_password_file=pw)}
    for match, kw in bad.items():
        with pytest.raises(SettingsError, match=match):
            ServiceSettings(**kw).bus()
