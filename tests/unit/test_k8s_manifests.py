"""deploy/k8s/ against the Kubernetes JSON schemas (offline: kubernetes-validate bundles them)
and against docker-compose.yml: a workload per compose service (a Deployment; the mapper a
StatefulSet) with the same command and FUSEMAP_* environment, the compose volumes on
PersistentVolumeClaims (the mapper's a claim per instance), the router and the API behind
Services, fusion and the mapper partitioned over several instances named by their pods,
detector workers scaled on FuseMap's dispatch-queue metrics, GPU workers on GPU nodes with
onnxruntime's CUDA provider, the router's ConfigMap the committed deploy/zenoh/router.json5."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest
import yaml

kubernetes_validate = pytest.importorskip("kubernetes_validate")

from fusemap.runtime import metrics as M  # noqa: E402
from fusemap.runtime.settings import SERVICE_SETTINGS, Detector2DSettings, env_name, load  # noqa: E402
from proto import keys  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
K8S = REPO / "deploy" / "k8s"
FILES = sorted(K8S.rglob("*.yaml"))
# the oldest Kubernetes docs/deploy.md names and the newest whose schemas the package bundles
VERSIONS = ("1.29.0", "1.37.0")


def documents() -> list[tuple[Path, dict]]:
    out = []
    for f in FILES:
        for doc in yaml.safe_load_all(f.read_text()):
            if doc is not None:
                out.append((f, doc))
    return out


DOCS = documents()
COMPOSE = yaml.safe_load((REPO / "docker-compose.yml").read_text())


def of_kind(kind: str) -> dict[str, dict]:
    found: dict[str, dict] = {}
    for _, d in DOCS:
        if d["kind"] == kind:
            assert d["metadata"]["name"] not in found, f"two {kind}s named {d['metadata']['name']}"
            found[d["metadata"]["name"]] = d
    return found


def workloads() -> dict[str, dict]:
    """The Deployments and StatefulSets by name (one name, one workload)."""
    deployments, statefulsets = of_kind("Deployment"), of_kind("StatefulSet")
    assert not deployments.keys() & statefulsets.keys()
    return {**deployments, **statefulsets}


#: the services partitioned by job: several instances, each named by its pod
PARTITIONED = {"fusion": "Deployment", "mapper": "StatefulSet"}
PARTITIONED_REPLICAS = 2
#: variables a workload sets otherwise than compose, on purpose: the mapper's state on its own claim
#: (no other instance's reachable, so no {instance}), and each partitioned pod's instance id
K8S_OWN = {"mapper": {"FUSEMAP_STATE_DIR": "/state/mapper"}}


def container(deployment: dict) -> dict:
    containers = deployment["spec"]["template"]["spec"]["containers"]
    assert len(containers) == 1, deployment["metadata"]["name"]
    return containers[0]


def env_of(deployment: dict) -> dict[str, str]:
    """The variables of a workload's container with a value (those from a field: :func:`env_from`)."""
    env = container(deployment).get("env", [])
    names = [e["name"] for e in env]
    assert len(names) == len(set(names)), f"{deployment['metadata']['name']}: a variable set twice"
    return {e["name"]: e["value"] for e in env if "valueFrom" not in e}


def env_from(deployment: dict) -> dict[str, dict]:
    """The variables of a workload's container taken from elsewhere: name -> its valueFrom."""
    return {e["name"]: e["valueFrom"] for e in container(deployment).get("env", []) if "valueFrom" in e}


def test_there_are_manifests():
    assert FILES and {"router.yaml", "api.yaml", "mapper.yaml", "fusion.yaml"} <= {f.name for f in FILES}


@pytest.mark.parametrize("version", VERSIONS)
@pytest.mark.parametrize("path,doc", DOCS, ids=[f"{p.relative_to(K8S)}:{d['kind']}/{d['metadata']['name']}" for p, d in DOCS])
def test_every_manifest_is_valid_against_the_kubernetes_schema(path, doc, version):
    # strict: a field the schema does not know is an error too (a typo is not silently ignored)
    kubernetes_validate.validate(doc, version, strict=True)


def test_the_schema_check_is_not_vacuous():
    for kind, name in (("Deployment", "fusion"), ("StatefulSet", "mapper")):
        dep = copy.deepcopy(of_kind(kind)[name])
        dep["spec"]["replicas"] = "one"
        with pytest.raises(kubernetes_validate.ValidationError):
            kubernetes_validate.validate(dep, VERSIONS[-1], strict=True)
        dep = copy.deepcopy(of_kind(kind)[name])
        container(dep)["envv"] = []
        with pytest.raises(kubernetes_validate.ValidationError):
            kubernetes_validate.validate(dep, VERSIONS[-1], strict=True)
    sts = copy.deepcopy(of_kind("StatefulSet")["mapper"])
    sts["spec"]["volumeClaimTemplates"][0]["spec"]["accessModes"] = "ReadWriteOnce"
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(sts, VERSIONS[-1], strict=True)
    hpa = copy.deepcopy(of_kind("HorizontalPodAutoscaler")["detector2d"])
    del hpa["spec"]["maxReplicas"]
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(hpa, VERSIONS[-1], strict=True)


def test_every_compose_service_has_a_deployment_with_its_command_and_environment():
    deployments = workloads()
    for name, svc in COMPOSE["services"].items():
        assert name in deployments, f"no Deployment for the compose service {name}"
        assert deployments[name]["kind"] == PARTITIONED.get(name, "Deployment"), name
        dep, c = deployments[name], container(deployments[name])
        if "image" in svc:                                   # the router: the same image and arguments
            assert c["image"] == svc["image"]
            assert c.get("args") == svc["command"] and "command" not in c
        else:                                                # our images, named as `docker compose build` names them
            assert c["image"] == f"{COMPOSE['name']}-{name}:latest"
            assert c["command"] == svc["command"]
        assert env_of(dep) == {k: str(v) for k, v in svc.get("environment", {}).items()} | K8S_OWN.get(name, {}), name
        # compose runs one of each partitioned service by default (`--scale` for more); Kubernetes two
        replicas = PARTITIONED_REPLICAS if name in PARTITIONED else svc.get("deploy", {}).get("replicas", 1)
        assert dep["spec"]["replicas"] == replicas, name


def test_every_variable_set_is_a_fusemap_setting():
    """Every variable a Deployment sets is read by a settings class, but the router's RUST_LOG
    (the eclipse/zenoh image's log filter: its refused logins, docs/security.md)."""
    known = {env_name(cls, f) for cls in SERVICE_SETTINGS.values() for f in cls.model_fields}
    for name, dep in workloads().items():
        unknown = (set(env_of(dep)) | set(env_from(dep))) - known - ({"RUST_LOG"} if name == "router" else set())
        assert not unknown, f"{name} sets {sorted(unknown)}, which no settings class reads"


def test_selectors_match_their_pods():
    deployments = workloads()
    for name, dep in deployments.items():
        labels = dep["spec"]["template"]["metadata"]["labels"]
        assert dep["spec"]["selector"]["matchLabels"].items() <= labels.items(), name
        others = [n for n, d in deployments.items() if n != name
                  and dep["spec"]["selector"]["matchLabels"].items() <= d["spec"]["template"]["metadata"]["labels"].items()]
        assert not others, f"{name}'s selector also selects {others}"
    for name, svc in of_kind("Service").items():
        assert any(svc["spec"]["selector"].items() <= d["spec"]["template"]["metadata"]["labels"].items()
                   for d in deployments.values()), f"Service {name} selects no Deployment's pods"


def test_the_router_and_the_api_are_services_on_the_ports_the_settings_name():
    services, deployments = of_kind("Service"), of_kind("Deployment")
    endpoint = COMPOSE["services"]["fusion"]["environment"]["FUSEMAP_ZENOH_CONNECT"]   # tcp/router:7447
    host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
    assert host in services and [p["port"] for p in services[host]["spec"]["ports"]] == [int(port)]
    router_ports = {p["name"]: p["containerPort"] for p in container(deployments["router"])["ports"]}
    assert services[host]["spec"]["ports"][0]["targetPort"] in router_ports
    api_port = int(env_of(deployments["api"])["FUSEMAP_API_PORT"])
    assert [p["port"] for p in services["api"]["spec"]["ports"]] == [api_port]
    assert [p["containerPort"] for p in container(deployments["api"])["ports"]] == [api_port]


def claim_templates() -> dict[str, dict]:
    """The StatefulSets' claim templates by name (a claim per instance: ``<name>-<pod>``)."""
    found = {}
    for sts in of_kind("StatefulSet").values():
        for c in sts["spec"].get("volumeClaimTemplates", []):
            assert c["metadata"]["name"] not in found
            found[c["metadata"]["name"]] = c
    return found


def test_the_compose_volumes_are_persistent_volume_claims_mounted_where_compose_mounts_them():
    claims, templates, deployments = of_kind("PersistentVolumeClaim"), claim_templates(), workloads()
    assert not claims.keys() & templates.keys()
    for name, svc in COMPOSE["services"].items():
        for vol in svc.get("volumes", []):
            source, target = vol.split(":")[:2]
            if source.startswith("."):
                continue                                    # a host folder (./models): docs/deploy.md says how
            assert source in COMPOSE["volumes"] and source in claims | templates, f"{name}: no claim for the volume {source}"
            pod = deployments[name]["spec"]["template"]["spec"]
            if source in templates:                         # a claim per instance: the template names the volume
                assert deployments[name]["kind"] == "StatefulSet"
                assert source not in {v["name"] for v in pod.get("volumes", [])}
                volume = source
            else:
                volume = next(v["name"] for v in pod["volumes"]
                              if v.get("persistentVolumeClaim", {}).get("claimName") == source)
                assert deployments[name]["spec"]["strategy"]["type"] == "Recreate"   # one writer of a ReadWriteOnce claim
            mounts = {m["name"]: m["mountPath"] for m in container(deployments[name]).get("volumeMounts", [])}
            assert mounts.get(volume) == target, f"{name} mounts {source} on {mounts.get(volume)}, compose on {target}"
            assert pod["securityContext"].get("fsGroup") == 65534    # writable by the images' user, nobody
    assert claims.keys() | templates.keys() == set(COMPOSE["volumes"])
    for claim in list(claims.values()) + list(templates.values()):
        assert claim["spec"]["accessModes"] == ["ReadWriteOnce"]


def test_fusion_and_the_mapper_are_partitioned_over_instances_named_by_their_pods():
    deployments = workloads()
    for name in PARTITIONED:
        dep = deployments[name]
        assert dep["spec"]["replicas"] == PARTITIONED_REPLICAS
        # each instance's id is its pod's name: the owner the coordinator records, the pod to look at
        assert env_from(dep) == {"FUSEMAP_INSTANCE": {"fieldRef": {"fieldPath": "metadata.name"}}}, name
        assert load(SERVICE_SETTINGS[name], instance="mapper-0").instance_id() == "mapper-0"
    # fusion holds nothing that must survive: a rolling update, a new pod up before an old one goes
    fusion = deployments["fusion"]["spec"]["strategy"]
    assert fusion == {"type": "RollingUpdate", "rollingUpdate": {"maxSurge": 1, "maxUnavailable": 0}}
    # the mapper: a StatefulSet (mapper-0, mapper-1, ...) behind its headless Service, a claim per instance
    sts = deployments["mapper"]
    governing = of_kind("Service")[sts["spec"]["serviceName"]]
    assert governing["spec"]["clusterIP"] == "None"
    assert governing["spec"]["selector"].items() <= sts["spec"]["template"]["metadata"]["labels"].items()
    (template,) = sts["spec"]["volumeClaimTemplates"]
    assert template["metadata"]["name"] == "mapper-state" and "mapper-state" not in of_kind("PersistentVolumeClaim")
    assert sts["spec"]["persistentVolumeClaimRetentionPolicy"] == {"whenDeleted": "Retain", "whenScaled": "Retain"}
    # its state on its own claim: no {instance} (no other instance's folder is reachable there), so a
    # mapper taking over a lost one's job maps it again from the source
    state = env_of(sts)["FUSEMAP_STATE_DIR"]
    assert "{instance}" not in state
    settings = load(SERVICE_SETTINGS["mapper"], state_dir=state, instance="mapper-1")
    assert settings.peer_state_folder("mapper-0") is None
    mounts = {m["name"]: m["mountPath"] for m in container(sts)["volumeMounts"]}
    assert state.startswith(mounts["mapper-state"] + "/")
    assert not {h["spec"]["scaleTargetRef"]["name"] for h in of_kind("HorizontalPodAutoscaler").values()} & {"fusion", "mapper"}


def test_every_workload_checks_its_own_service():
    """Each pod's probes ask whether its own service's instance is alive (compose's health check)."""
    for name, dep in workloads().items():
        c = container(dep)
        for probe in ("startupProbe", "livenessProbe", "readinessProbe"):
            command = c.get(probe, {}).get("exec", {}).get("command", [])
            if command[:3] == ["python", "-m", "fusemap.runtime.health"]:
                assert command[3:] == [name.removesuffix("-gpu")], (name, probe, command)
            if name in COMPOSE["services"] and command and name != "router" and command[0] == "python":
                assert ["CMD", *command] == COMPOSE["services"][name]["healthcheck"]["test"], (name, probe)


def test_the_router_config_map_is_the_committed_router_configuration():
    (cm,) = of_kind("ConfigMap").values()
    assert cm["data"]["router.json5"] == (REPO / "deploy" / "zenoh" / "router.json5").read_text()


def test_detector_workers_scale_on_the_dispatch_queue_the_fusion_service_exports():
    deployments, hpas = of_kind("Deployment"), of_kind("HorizontalPodAutoscaler")
    fusion_source = (REPO / "services" / "fusion" / "main.py").read_text()
    scaled = {}
    for name, hpa in hpas.items():
        target = hpa["spec"]["scaleTargetRef"]
        assert target["kind"] == "Deployment" and target["name"] in deployments
        worker_kind = container(deployments[target["name"]])["command"][-1].split(".")[1]   # services.<kind>.main
        assert worker_kind in keys.WORKER_KINDS
        names = []
        for m in hpa["spec"]["metrics"]:
            assert m["type"] == "External"
            metric = m["external"]["metric"]
            short = metric["name"].removeprefix(M.PREFIX)
            assert metric["name"] == M.PREFIX + short and short in M.HELP, metric["name"]
            assert f'"{short}"' in fusion_source                              # a gauge the fusion service sets
            assert metric["selector"]["matchLabels"] == {"kind": worker_kind}
            names.append(metric["name"])
        assert "fusemap_dispatch_pending" in names                          # the queue depth
        assert 1 <= hpa["spec"]["minReplicas"] <= hpa["spec"]["maxReplicas"]
        scaled[target["name"]] = worker_kind
    assert {"detector2d", "detector3d", "detector2d-gpu"} <= scaled.keys()


def test_gpu_workers_run_on_gpu_nodes_with_the_cuda_provider():
    deployments = workloads()
    gpu = deployments["detector2d-gpu"]
    pod = gpu["spec"]["template"]["spec"]
    assert pod["nodeSelector"] == {"nvidia.com/gpu.present": "true"}
    assert container(gpu)["resources"]["limits"]["nvidia.com/gpu"] == 1
    assert container(gpu)["command"] == container(deployments["detector2d"])["command"]
    env, cpu_env = env_of(gpu), env_of(deployments["detector2d"])
    assert {k: v for k, v in env.items() if k != "FUSEMAP_DETECTOR2D_PROVIDERS"} == cpu_env
    providers = load(Detector2DSettings, detector2d_providers=env["FUSEMAP_DETECTOR2D_PROVIDERS"]).providers()
    assert providers == ["CUDAExecutionProvider", "CPUExecutionProvider"]
    for name, dep in deployments.items():                                  # nobody else asks for a GPU
        if name != "detector2d-gpu":
            assert "nvidia.com/gpu" not in container(dep).get("resources", {}).get("limits", {})
            assert "nodeSelector" not in dep["spec"]["template"]["spec"]
