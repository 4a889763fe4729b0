"""Who may do what on the bus: the roles, their rights, and the zenoh router configuration built
from them (user/password authentication and access control), with the credentials of each role.

Every session authenticates to the router with zenoh's user/password authentication
(``transport/auth/usrpwd``): the user is a role, one per kind of service (``api``, ``coordinator``, ``source``,
``fusion``, ``mapper``, ``detector2d``, ``detector3d``), plus ``bridge`` (a live robot: frames and
the controls of its jobs), ``supervisor`` (the local stack's supervisor) and ``admin`` (an
operator's tools: every ``fusemap/**`` key and the router's admin space). The router's access
control (``access_control``, default deny) lets each role use only the keys of :data:`ROLES`:
a put, a subscription, a query, a queryable and its replies, a liveliness token, a liveliness
subscription or get are each allowed on the keys the role's services use (read off the services:
``services/*/main.py``, ``fusemap/runtime/dispatch.py``, ``liveness.py``, ``service.py``,
``health.py``), and on no other. A session authenticated as the detector role may still connect,
but its put of an end-of-stream or of fused detections is dropped by the router and reaches no
one (``tests/integration/test_bus_access.py``).

How a right becomes zenoh rules (the router's view: *ingress* is what a session sends to the
router, *egress* what the router sends to it):

=================  =====================================================  ======================
right              ingress (from the role)                                egress (to the role)
=================  =====================================================  ======================
``put``            ``put``                                                --
``subscribe``      ``declare_subscriber``                                 ``put``
``query``          ``query``                                              ``reply``
``answer``         ``declare_queryable``, ``reply``                       ``query``
``token``          ``liveliness_token``                                   --
``watch``          ``declare_liveliness_subscriber``, ``liveliness_query``  ``liveliness_token``
``sample_replies`` --                                                     ``reply``
=================  =====================================================  ======================

A query is checked against its own key expression, wildcards included: the API's one get on
``fusemap/metrics/**`` reaches a service's metrics queryable only if that service may receive
queries on ``fusemap/metrics/**`` (zenoh 1.10: an allow rule must *include* the key; measured),
so every service role has that egress right as well.

    python -m fusemap.runtime.access router-config FILE    # (re)write deploy/zenoh/router.json5
    python -m fusemap.runtime.access credentials DIR       # new random passwords: DIR/users.txt, DIR/<role>.password
    python -m fusemap.runtime.access credentials --dev deploy/zenoh/dev    # the committed development ones

docs/security.md says what this protects against and what it does not.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import secrets
import sys
from dataclasses import dataclass
from pathlib import Path

from proto import keys

# where the router of docker-compose.yml and deploy/k8s reads the user/password dictionary
USERS_FILE = "/run/secrets/zenoh-users"
# the passwords are 32 random bytes as URL-safe base64 (43 characters, no ':')
PASSWORD_BYTES = 32

P = keys.PREFIX
JOB = f"{P}/jobs/*"
CONTROL, FRAMES, FUSED, ERRORS = f"{JOB}/control", f"{JOB}/frames", f"{JOB}/fused", f"{JOB}/errors"
LIFECYCLE = f"{JOB}/lifecycle"                     # every control the services obey: the coordinator's alone
MAP, MAP_UPDATES, SOURCE_STATUS = f"{JOB}/map", f"{JOB}/map/updates", f"{JOB}/source"
SOURCE_OPEN = f"{P}/source/*/open"
OWNERS = f"{P}/owners/*/*"                        # the owner keys of fusion's and the mapper's instances
COORDINATOR_JOBS = keys.COORDINATOR_JOBS
ALL_METRICS = keys.ALL_METRICS                   # the API's one get that gathers every service's metrics
SUPERVISORS = f"{P}/supervisor/*"
#: the ROS 2 topics the ROS 2 bridge (services/ros2bridge) reads, on rmw_zenoh's keys
#: ``<domain_id>/<topic>/<DDS type name>/<type hash>`` (fusemap.runtime.ros2.topic_key): any domain,
#: any topic, any hash, but only of the message types it decodes (Image, CompressedImage,
#: CameraInfo, tf, PoseStamped, Odometry: fusemap.runtime.ros2.TYPES, in its order); rmw_zenoh's
#: liveliness tokens (``@ros2_lv/...``, a verbatim chunk) and every other type stay out of reach
ROS2_TYPES = ("sensor_msgs::msg::dds_::Image_", "sensor_msgs::msg::dds_::CompressedImage_",
              "sensor_msgs::msg::dds_::CameraInfo_",
              "tf2_msgs::msg::dds_::TFMessage_", "geometry_msgs::msg::dds_::PoseStamped_",
              "nav_msgs::msg::dds_::Odometry_")
ROS2_TOPICS = tuple(f"*/**/{t}/*" for t in ROS2_TYPES)
#: /tf_static, which rmw_zenoh publishes TRANSIENT_LOCAL with zenoh-ext's AdvancedPublisher (a cache
#: and a liveliness token) and the bridge reads with an AdvancedSubscriber: its history query
#: ``<key>/@adv/**`` and its late-joiner queries on each publisher's token key, which the caches
#: answer with their samples on the topic's own keys (:data:`TF_STATIC_HISTORY`; the replies:
#: :data:`TF_STATIC`), and its liveliness subscription (history on) to the publishers' tokens
#: ``<key>/@adv/pub/<zid>/<eid>/<meta or _>`` (:data:`TF_STATIC_PUBLISHERS`);
#: ``@adv`` is a verbatim chunk, so no wildcard of another rule reaches it (nor these any other topic's)
TF_STATIC = "*/tf_static/tf2_msgs::msg::dds_::TFMessage_/*"
TF_STATIC_HISTORY, TF_STATIC_PUBLISHERS = f"{TF_STATIC}/@adv/**", f"{TF_STATIC}/@adv/pub/**"
ROS2_BRIDGE = "ros2bridge"                        # the service that logs in as the bridge role


@dataclass(frozen=True)
class Role:
    """One bus user and the keys it may use, right by right (key expressions; see the module
    docstring for the zenoh messages each right allows)."""

    name: str
    description: str
    put: tuple[str, ...] = ()
    subscribe: tuple[str, ...] = ()
    query: tuple[str, ...] = ()
    answer: tuple[str, ...] = ()                 # its queryables: it receives queries there and replies
    token: tuple[str, ...] = ()                  # liveliness tokens it holds
    watch: tuple[str, ...] = ()                  # liveliness keys it subscribes to or gets
    answer_wildcards: tuple[str, ...] = ()       # wildcard queries of other roles its queryables may receive
    #: keys of the replies to its queries that come on another key than the query's: a zenoh-ext
    #: cache answers ``<key>/@adv/**`` with its samples, on their own keys (a reply is checked
    #: against its own key expression; measured with zenoh 1.10)
    sample_replies: tuple[str, ...] = ()

    def rules(self) -> list[dict]:
        """The zenoh ``access_control`` rules of this role (allow rules; the default is deny)."""
        def rule(what: str, messages: list[str], flow: str, key_exprs) -> dict:
            return {"id": f"{self.name}-{what}", "permission": "allow", "flows": [flow],
                    "messages": messages, "key_exprs": list(key_exprs)}

        out = []
        if self.put:
            out.append(rule("put", ["put"], "ingress", self.put))
        if self.subscribe:
            out += [rule("subscribe", ["declare_subscriber"], "ingress", self.subscribe),
                    rule("receive", ["put"], "egress", self.subscribe)]
        if self.query:
            out += [rule("query", ["query"], "ingress", self.query),
                    rule("replies", ["reply"], "egress", self.query)]
        if self.sample_replies:
            out.append(rule("sample-replies", ["reply"], "egress", self.sample_replies))
        if self.answer:
            out += [rule("answer", ["declare_queryable", "reply"], "ingress", self.answer),
                    rule("queries", ["query"], "egress", self.answer + self.answer_wildcards)]
        if self.token:
            out.append(rule("token", ["liveliness_token"], "ingress", self.token))
        if self.watch:
            out += [rule("watch", ["declare_liveliness_subscriber", "liveliness_query"], "ingress", self.watch),
                    rule("tokens", ["liveliness_token"], "egress", self.watch)]
        return out


def service_role(name: str, description: str, *, put=(), subscribe=(), query=(), answer=(), token=(), watch=()) -> Role:
    """The role of a FuseMap service: its own rights plus what every service has
    (:class:`fusemap.runtime.service.Service`): its liveliness token ``fusemap/alive/{name}/*``,
    its metrics queryable ``fusemap/metrics/{name}/*`` (asked with the API's wildcard get), and the
    health check's liveliness get of its own token (``python -m fusemap.runtime.health``, run
    with the service's environment, so with its credentials)."""
    alive, metrics = keys.alive_of(name), f"{P}/metrics/{name}/*"
    return Role(name, description, put=tuple(put), subscribe=tuple(subscribe), query=tuple(query),
                answer=(metrics, *answer), token=(alive, *token), watch=(alive, *watch),
                answer_wildcards=(ALL_METRICS,))


def _worker_role(kind: str) -> Role:
    return service_role(kind, f"a {kind} worker: its worker token and the infer queryable fusion asks",
                        answer=(f"{keys.workers(kind)}/infer",), token=(keys.workers(kind),))


ROLES: dict[str, Role] = {r.name: r for r in (
    service_role("api", "the API: asks the coordinator for jobs, reads maps, map updates and metrics, "
                        "watches who is alive",
                 subscribe=(MAP_UPDATES,), query=(COORDINATOR_JOBS, MAP, ALL_METRICS, SUPERVISORS),
                 watch=(keys.ALL_ALIVE, keys.ALL_WORKERS, SUPERVISORS)),
    service_role("coordinator", "the job coordinator: answers the API's job commands, opens sources and asks "
                                "them to re-send, follows fused frames, frame errors, source statuses and "
                                "the live bridges' end-of-stream controls, publishes every job's "
                                "end-of-stream and cancel controls, hands jobs to fusion and mapper "
                                "instances (their owner keys)",
                 put=(LIFECYCLE,), subscribe=(FUSED, SOURCE_STATUS, ERRORS, CONTROL),
                 query=(SOURCE_OPEN, SOURCE_STATUS, MAP, OWNERS), answer=(COORDINATOR_JOBS,), watch=(keys.ALL_ALIVE,)),
    service_role("source", "the source service: streams a job's frames and its status; answers open requests "
                           "and status queries",
                 put=(FRAMES, SOURCE_STATUS), subscribe=(FUSED, LIFECYCLE, ERRORS),
                 answer=(SOURCE_OPEN, SOURCE_STATUS)),
    service_role("fusion", "the fusion service: takes jobs on its owner key, reads their frames, asks the "
                           "detector workers, publishes fused detections and frame errors",
                 put=(FUSED, ERRORS), subscribe=(FRAMES,),
                 query=tuple(f"{keys.workers(k)}/infer" for k in keys.WORKER_KINDS),
                 answer=(f"{P}/owners/fusion/*",), watch=tuple(keys.workers(k) for k in keys.WORKER_KINDS)),
    service_role("mapper", "the mapper: takes jobs on its owner key, reads their fused detections and "
                           "controls, publishes map updates, answers their map queries",
                 put=(MAP_UPDATES,), subscribe=(FUSED, LIFECYCLE), answer=(MAP, f"{P}/owners/mapper/*")),
    _worker_role("detector2d"),
    _worker_role("detector3d"),
    Role("bridge", "a live robot bridge: publishes the frames of its jobs and their end-of-stream (for the "
                   "coordinator, which takes it only with the job's bridge token), reads what comes back; "
                   "the ROS 2 bridge service also reads the robot's camera, camera-info and pose topics on "
                   "rmw_zenoh's keys (and /tf_static's publishers' caches and tokens) and holds a service's "
                   "liveliness token and metrics queryable",
         put=(FRAMES, CONTROL), subscribe=(FUSED, MAP_UPDATES, ERRORS, *ROS2_TOPICS), query=(MAP, TF_STATIC_HISTORY),
         answer=(f"{P}/metrics/{ROS2_BRIDGE}/*",), token=(keys.alive_of(ROS2_BRIDGE),),
         watch=(keys.alive_of(ROS2_BRIDGE), TF_STATIC_PUBLISHERS), answer_wildcards=(ALL_METRICS,),
         sample_replies=(TF_STATIC,)),
    Role("supervisor", "the local stack's supervisor (fusemap up): its token and the queryable of its "
                       "processes' state",
         answer=(SUPERVISORS,), token=(SUPERVISORS,)),
    Role("admin", "an operator's tools (bench, fusemap job-rerun, debugging): every FuseMap key and the "
                  "router's admin space",
         put=(f"{P}/**",), subscribe=(f"{P}/**",), query=(f"{P}/**", "@/**"), answer=(f"{P}/**",),
         token=(f"{P}/**",), watch=(f"{P}/**",)),
)}


def access_control() -> dict:
    """zenoh's ``access_control`` section: default deny, each role's rules for its user."""
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": [r for role in ROLES.values() for r in role.rules()],
        "subjects": [{"id": name, "usernames": [name]} for name in ROLES],
        "policies": [{"id": name, "rules": [r["id"] for r in role.rules()], "subjects": [name]}
                     for name, role in ROLES.items()],
    }


def router_config(users_file: str = USERS_FILE) -> dict:
    """The router's configuration (deploy/zenoh/router.json5): router mode, no multicast
    scouting, user/password authentication from ``users_file``, and :func:`access_control`.
    Its listen endpoints come from the command line (``zenohd --listen``) or
    :func:`fusemap.runtime.bus.open_router`."""
    return {
        "mode": "router",
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"auth": {"usrpwd": {"dictionary_file": users_file}}},
        "access_control": access_control(),
    }


HEADER = """\
// FuseMap's zenoh router: user/password authentication and access control (default deny).
// Generated by `python -m fusemap.runtime.access router-config deploy/zenoh/router.json5` from
// fusemap/runtime/access.py (ROLES): change the roles there, not here. docs/security.md explains it.
// Users and passwords: the dictionary file below ("user:password" lines, no comments), mounted
// by docker-compose.yml from deploy/zenoh/dev/ (development credentials) or $ZENOH_SECRETS_DIR.
"""


def router_config_text(users_file: str = USERS_FILE) -> str:
    """:func:`router_config` as the text of deploy/zenoh/router.json5 (JSON with a comment header)."""
    return HEADER + json.dumps(router_config(users_file), indent=2) + "\n"


def read_router_config(path: str | os.PathLike) -> dict:
    """The configuration in a file :func:`router_config_text` wrote (its ``//`` header dropped)."""
    lines = Path(path).read_text().splitlines()
    return json.loads("\n".join(line for line in lines if not line.lstrip().startswith("//")))


def new_password() -> str:
    return secrets.token_urlsafe(PASSWORD_BYTES)


def dev_password(role: str) -> str:
    """The development password of a role (deploy/zenoh/dev/, committed: known to everyone who
    has the repository, so it keeps out only clients that do not have it)."""
    return f"dev-{role}-insecure-not-secret"


def write_credentials(folder: str | os.PathLike, roles=None, dev: bool = False) -> dict[str, str]:
    """New random passwords (``dev``: the marked :func:`dev_password` ones) for ``roles``
    (default: every role) in ``folder``: ``users.txt`` (the router's dictionary) and
    ``<role>.password`` (one service's password). The folder is made readable by its owner only;
    the files are readable by all (the containers run as ``nobody`` and read them through bind
    mounts), so keep the folder's mode. Returns role -> password."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    os.chmod(folder, 0o700)
    passwords = {name: dev_password(name) if dev else new_password() for name in (roles or ROLES)}
    for name, pw in passwords.items():
        (folder / f"{name}.password").write_text(pw + "\n")
    (folder / "users.txt").write_text("".join(f"{name}:{pw}\n" for name, pw in passwords.items()))
    for f in [folder / "users.txt", *(folder / f"{n}.password" for n in passwords)]:
        os.chmod(f, 0o644)
    return passwords


def read_password(path: str | os.PathLike) -> str:
    """The password in a ``<role>.password`` file: its first line, without surrounding blanks;
    ValueError when there is none."""
    text = Path(path).read_text()
    first = text.splitlines()[0].strip() if text.strip() else ""
    if not first:
        raise ValueError("the file holds no password")
    return first


# -- the local stack (``fusemap up``): the compose file's secrets and router configuration as host files --
SECRETS_DIR_VARIABLE = "ZENOH_SECRETS_DIR"        # the folder of your own credentials (compose interpolates it)
CONTAINER_SECRETS = "/run/secrets/"
_VARIABLE = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(?::?-([^}]*))?\}")


def interpolate(value: str, environ=None) -> str:
    """``${NAME}``, ``${NAME:-default}`` and ``${NAME-default}`` of a compose value, from
    ``environ`` (default: this process's environment), as compose substitutes them."""
    environ = os.environ if environ is None else environ

    def one(m: re.Match) -> str:
        name, default = m.group(1), m.group(2)
        got = environ.get(name)
        if got is None or (got == "" and ":-" in m.group(0)):
            return default if default is not None else ""
        return got
    return _VARIABLE.sub(one, value)


def compose_secrets(doc: dict, compose_dir: str | os.PathLike, environ=None) -> dict[str, Path]:
    """The host file of each top-level ``secrets`` entry of a compose document (``file:``,
    interpolated, relative to the compose file's folder)."""
    out = {}
    for name, spec in (doc.get("secrets") or {}).items():
        if isinstance(spec, dict) and "file" in spec:
            out[name] = (Path(compose_dir) / interpolate(str(spec["file"]), environ)).resolve()
    return out


def _mounted(entries, top: dict[str, Path], default_dir: str) -> dict[str, Path]:
    """container path -> host file of a service's ``secrets`` / ``configs`` list (short or long syntax)."""
    out = {}
    for e in entries or []:
        source, target = (e, e) if isinstance(e, str) else (e["source"], e.get("target", e["source"]))
        if source in top:
            out[target if target.startswith("/") else default_dir + target] = top[source]
    return out


def local_secret_env(env: dict[str, str], svc: dict, doc: dict, compose_dir: str | os.PathLike,
                     environ=None) -> dict[str, str]:
    """A compose service's environment with each value that names a secret it mounts
    (``/run/secrets/zenoh-password``) replaced by that secret's host file, as ``fusemap up``
    runs the service as a local process."""
    mounted = _mounted(svc.get("secrets"), compose_secrets(doc, compose_dir, environ), CONTAINER_SECRETS)
    return {k: str(mounted.get(v, v)) for k, v in env.items()}


def local_router_files(doc: dict, compose_dir: str | os.PathLike, environ=None) -> tuple[str | None, str | None]:
    """(router configuration, users' dictionary) of the compose file's router as host files: the
    ``configs`` entry its ``--config`` names and the secret its configuration's
    ``dictionary_file`` names; (None, None) for a router without ``--config``."""
    router = (doc.get("services") or {}).get("router") or {}
    command = list(router.get("command") or [])
    if "--config" not in command:
        return None, None
    target = command[command.index("--config") + 1]
    configs = {n: (Path(compose_dir) / interpolate(str(c["file"]), environ)).resolve()
               for n, c in (doc.get("configs") or {}).items() if isinstance(c, dict) and "file" in c}
    config = _mounted(router.get("configs"), configs, "/").get(target)
    if config is None:
        return None, None
    users_in_container = read_router_config(config).get("transport", {}).get("auth", {}).get("usrpwd", {}).get("dictionary_file")
    users = _mounted(router.get("secrets"), compose_secrets(doc, compose_dir, environ), CONTAINER_SECRETS).get(users_in_container)
    return str(config), str(users) if users else None


def password_of(role: str, users_file: str | os.PathLike) -> str:
    """The password of ``role`` in a users' dictionary (``user:password`` lines); KeyError when
    the dictionary has no such user (for the local stack's supervisor and tests, which run as
    the same host user as the router)."""
    for line in Path(users_file).read_text().splitlines():
        user, sep, password = line.partition(":")
        if sep and user.strip() == role:
            return password.strip()
    raise KeyError(f"{users_file} has no user {role!r}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m fusemap.runtime.access", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="what", required=True)
    rc = sub.add_parser("router-config", help="write the router's configuration (deploy/zenoh/router.json5)")
    rc.add_argument("file")
    rc.add_argument("--users-file", default=USERS_FILE, help=f"the dictionary file it names (default {USERS_FILE})")
    cr = sub.add_parser("credentials", help="write new random passwords: DIR/users.txt and DIR/<role>.password")
    cr.add_argument("dir")
    cr.add_argument("--dev", action="store_true", help="the marked development passwords of deploy/zenoh/dev/ instead")
    args = ap.parse_args(argv)
    if args.what == "router-config":
        Path(args.file).write_text(router_config_text(args.users_file))
    else:
        write_credentials(args.dir, dev=args.dev)
        print(f"wrote {len(ROLES)} {'development ' if args.dev else ''}passwords and users.txt to {args.dir}; "
              f"ZENOH_SECRETS_DIR={Path(args.dir).resolve()} docker compose up", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
