"""deploy/k8s/, a kustomize base and two overlays (cpu, gpu), rendered here as `kubectl apply -k`
renders them (:func:`kustomize_build`: no kubectl or kustomize binary needed) and checked: every
rendered object against the Kubernetes JSON schemas (offline: kubernetes-validate bundles them);
against docker-compose.yml: a workload per compose service (a Deployment; the mapper a
StatefulSet) with the same command and FUSEMAP_* environment, the compose volumes on
PersistentVolumeClaims (the mapper's a claim per instance), the router and the API behind
Services, fusion and the mapper partitioned over several instances named by their pods;
detector workers scaled on FuseMap's dispatch-queue metrics by autoscalers that alone set their
replicas, GPU workers on GPU nodes with onnxruntime's CUDA provider, the router's ConfigMap
generated from deploy/zenoh/router.json5; every pod under the "restricted" Pod Security Standard,
a PodDisruptionBudget for every workload of several pods, and NetworkPolicies that let only the
roles' pods reach the router."""

from __future__ import annotations

import copy
import hashlib
import json
from pathlib import Path

import pytest
import yaml

kubernetes_validate = pytest.importorskip("kubernetes_validate")

from fusemap.runtime import metrics as M  # noqa: E402
from fusemap.runtime.settings import SERVICE_SETTINGS, Detector2DSettings, env_name, load  # noqa: E402
from proto import keys  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
K8S = REPO / "deploy" / "k8s"
ROUTER_JSON5 = REPO / "deploy" / "zenoh" / "router.json5"
# the oldest Kubernetes docs/deploy.md names and the newest whose schemas the package bundles
VERSIONS = ("1.29.0", "1.37.0")
OVERLAYS = ("cpu", "gpu")


# --- kustomize, the part of it these kustomizations use -------------------------------------------
#
# kustomize itself is a Go program (kubectl carries it as `apply -k`); no PyPI package builds a
# kustomization. So this renders one as `kustomize build` does, for the features deploy/k8s uses
# and no others: `resources` (files, and folders holding a kustomization, each built on its own),
# a `configMapGenerator` of files (the ConfigMap named <name>-<hash of its content>, kustomize's
# hash, and that name put wherever a pod names the ConfigMap), and kustomize's load restriction (a
# kustomization reads no file outside its own folder; `kubectl apply -k` refuses it). Any other
# field in a kustomization is refused, so an overlay cannot use a feature this does not render.

KUSTOMIZATION_FIELDS = {"apiVersion", "kind", "resources", "configMapGenerator"}
GENERATOR_FIELDS = {"name", "files", "options"}
GENERATOR_OPTIONS = {"labels"}


class KustomizeError(Exception):
    pass


def go_json(value) -> str:
    """``value`` as Go's encoding/json writes it: keys sorted, no spaces, <, > and & escaped."""
    text = json.dumps(value, sort_keys=True, separators=(",", ":"), ensure_ascii=False)
    for char, escaped in (("&", "\\u0026"), ("<", "\\u003c"), (">", "\\u003e"),
                          ("\u2028", "\\u2028"), ("\u2029", "\\u2029")):
        text = text.replace(char, escaped)
    return text


def configmap_hash(name: str, data: dict[str, str]) -> str:
    """kustomize's name suffix for a generated ConfigMap (api/hasher: the sha256 of its kind, name
    and data, the first ten hex digits with 0, 1, 3, a, e spelled g, h, k, m, t)."""
    digest = hashlib.sha256(go_json({"kind": "ConfigMap", "name": name, "data": data}).encode()).hexdigest()
    return digest[:10].translate(str.maketrans("013ae", "ghkmt"))


def _inside(root: Path, entry: str) -> Path:
    path = (root / entry).resolve()                    # through symbolic links, as kustomize does
    if not path.is_relative_to(root):
        raise KustomizeError(f"security; file '{path}' is not in or below '{root}'")
    return path


def _accumulate(root: Path, stack: tuple[Path, ...]) -> tuple[list[dict], dict[str, str]]:
    if root in stack:
        raise KustomizeError(f"cycle: {root} includes itself")
    k = yaml.safe_load((root / "kustomization.yaml").read_text())
    if k.get("apiVersion") != "kustomize.config.k8s.io/v1beta1" or k.get("kind") != "Kustomization":
        raise KustomizeError(f"{root}: not a kustomize.config.k8s.io/v1beta1 Kustomization")
    if set(k) - KUSTOMIZATION_FIELDS:
        raise KustomizeError(f"{root}: {sorted(set(k) - KUSTOMIZATION_FIELDS)} not rendered by this test")
    docs: list[dict] = []
    renamed: dict[str, str] = {}
    for entry in k.get("resources", []):
        path = (root / entry).resolve()
        if path.is_dir():                               # another kustomization: anywhere, built on its own
            sub_docs, sub_renamed = _accumulate(path, (*stack, root))
            docs += sub_docs
            renamed |= sub_renamed
            continue
        for doc in yaml.safe_load_all(_inside(root, entry).read_text()):
            if doc is None:
                continue
            if not (doc.get("apiVersion") and doc.get("kind") and doc.get("metadata", {}).get("name")):
                raise KustomizeError(f"{path}: an object without apiVersion, kind or metadata.name")
            docs.append(doc)
    for gen in k.get("configMapGenerator", []):
        if set(gen) - GENERATOR_FIELDS or set(gen.get("options", {})) - GENERATOR_OPTIONS:
            raise KustomizeError(f"{root}: a configMapGenerator field this test does not render: {gen}")
        data = {}
        for entry in gen["files"]:
            key, _, source = entry.rpartition("=")
            data[key or Path(source).name] = _inside(root, source).read_text()
        name = f"{gen['name']}-{configmap_hash(gen['name'], data)}"
        metadata = {"name": name} | ({"labels": gen["options"]["labels"]} if gen.get("options", {}).get("labels") else {})
        docs.append({"apiVersion": "v1", "kind": "ConfigMap", "metadata": metadata, "data": data})
        renamed[gen["name"]] = name
    return docs, renamed


def _pod_specs(doc: dict) -> list[dict]:
    return [doc["spec"]["template"]["spec"]] if doc["kind"] in {"Deployment", "StatefulSet", "DaemonSet", "Job"} else []


def _rename_config_maps(doc: dict, renamed: dict[str, str]) -> None:
    """Where a pod names a ConfigMap (kustomize's nameReference for ConfigMaps in pod templates)."""
    def fix(ref: dict | None) -> None:
        if ref and ref.get("name") in renamed:
            ref["name"] = renamed[ref["name"]]

    for pod in _pod_specs(doc):
        for vol in pod.get("volumes", []):
            fix(vol.get("configMap"))
            for src in vol.get("projected", {}).get("sources", []):
                fix(src.get("configMap"))
        for c in pod.get("containers", []) + pod.get("initContainers", []):
            for env in c.get("env", []):
                fix(env.get("valueFrom", {}).get("configMapKeyRef"))
            for env in c.get("envFrom", []):
                fix(env.get("configMapRef"))


def kustomize_build(path: Path) -> tuple[list[dict], dict[str, str]]:
    """The objects ``kubectl apply -k path`` applies, and the generated ConfigMaps' names by the
    names the kustomizations give them."""
    docs, renamed = _accumulate(path.resolve(), ())
    docs = copy.deepcopy(docs)
    for doc in docs:
        _rename_config_maps(doc, renamed)
    ids = [(d["apiVersion"].split("/")[0] if "/" in d["apiVersion"] else "", d["kind"], d["metadata"]["name"]) for d in docs]
    if len(ids) != len(set(ids)):
        raise KustomizeError(f"{path}: an object twice: {sorted(i for i in ids if ids.count(i) > 1)}")
    return docs, renamed


RENDERED = {overlay: kustomize_build(K8S / "overlays" / overlay) for overlay in OVERLAYS}
COMPOSE = yaml.safe_load((REPO / "docker-compose.yml").read_text())


@pytest.fixture(params=OVERLAYS)
def overlay(request) -> str:
    return request.param


@pytest.fixture
def docs(overlay) -> list[dict]:
    return RENDERED[overlay][0]


def of_kind(docs: list[dict], kind: str) -> dict[str, dict]:
    found: dict[str, dict] = {}
    for d in docs:
        if d["kind"] == kind:
            assert d["metadata"]["name"] not in found, f"two {kind}s named {d['metadata']['name']}"
            found[d["metadata"]["name"]] = d
    return found


def workloads(docs: list[dict]) -> dict[str, dict]:
    """The Deployments and StatefulSets by name (one name, one workload)."""
    deployments, statefulsets = of_kind(docs, "Deployment"), of_kind(docs, "StatefulSet")
    assert not deployments.keys() & statefulsets.keys()
    return {**deployments, **statefulsets}


def hpa_targets(docs: list[dict]) -> set[str]:
    return {h["spec"]["scaleTargetRef"]["name"] for h in of_kind(docs, "HorizontalPodAutoscaler").values()}


#: the services partitioned by job: several instances, each named by its pod
PARTITIONED = {"fusion": "Deployment", "mapper": "StatefulSet"}
PARTITIONED_REPLICAS = 2
#: variables a workload sets otherwise than compose, on purpose: the mapper's state on its own claim
#: (no other instance's reachable, so no {instance}), and each partitioned pod's instance id
K8S_OWN = {"mapper": {"FUSEMAP_STATE_DIR": "/state/mapper"}}
#: the compose service each overlay's 2D workers stand for
DETECTOR2D = {"cpu": "detector2d", "gpu": "detector2d-gpu"}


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


def pod_labels(workload: dict) -> dict[str, str]:
    return workload["spec"]["template"]["metadata"]["labels"]


def selects(selector: dict, labels: dict[str, str]) -> bool:
    """A Kubernetes label selector (matchLabels and matchExpressions) against a pod's labels."""
    if not selector.get("matchLabels", {}).items() <= labels.items():
        return False
    for e in selector.get("matchExpressions", []):
        op, key, values = e["operator"], e["key"], e.get("values", [])
        ok = {"In": key in labels and labels[key] in values, "NotIn": labels.get(key) not in values,
              "Exists": key in labels, "DoesNotExist": key not in labels}[op]
        if not ok:
            return False
    return True


# --- the kustomizations ----------------------------------------------------------------------------

def test_there_are_a_base_and_the_two_overlays():
    assert (K8S / "base" / "kustomization.yaml").is_file()
    for overlay in OVERLAYS:
        assert (K8S / "overlays" / overlay / "kustomization.yaml").is_file()
        assert {"router", "api", "fusion", "coordinator", "source", "detector3d"} <= of_kind(RENDERED[overlay][0], "Deployment").keys()
        assert "mapper" in of_kind(RENDERED[overlay][0], "StatefulSet")
    # every manifest under deploy/k8s is in an overlay's rendering (none forgotten in resources)
    rendered = {(d["kind"], d["metadata"]["name"]) for docs, _ in RENDERED.values() for d in docs}
    for f in sorted(K8S.rglob("*.yaml")):
        if f.name != "kustomization.yaml":
            for d in yaml.safe_load_all(f.read_text()):
                assert d is None or (d["kind"], d["metadata"]["name"]) in rendered, f"{f.relative_to(K8S)}: in no overlay"


def test_the_renderer_does_what_kustomize_does_and_refuses_what_it_does_not_render(tmp_path):
    # kustomize's own test vectors (api/hasher/hasher_test.go): its ConfigMap name suffixes
    assert configmap_hash("", {"one": ""}) == "9g67k2htb6"
    assert go_json({"name": "", "kind": "ConfigMap", "data": {"b": "<&>", "a": "é"}}) == \
        '{"data":{"a":"é","b":"\\u003c\\u0026\\u003e"},"kind":"ConfigMap","name":""}'
    kust = "apiVersion: kustomize.config.k8s.io/v1beta1\nkind: Kustomization\n"
    (tmp_path / "data.txt").write_text("x")
    (tmp_path / "k").mkdir()
    # a file above the kustomization's folder: kubectl apply -k refuses it, and so does this
    (tmp_path / "k" / "kustomization.yaml").write_text(kust + "configMapGenerator:\n  - {name: c, files: [../data.txt]}\n")
    with pytest.raises(KustomizeError, match="not in or below"):
        kustomize_build(tmp_path / "k")
    (tmp_path / "k" / "kustomization.yaml").write_text(kust + "resources: [../data.txt]\n")
    with pytest.raises(KustomizeError, match="not in or below"):
        kustomize_build(tmp_path / "k")
    # a field it does not render (patches, namePrefix, ...) is refused, not ignored
    (tmp_path / "k" / "kustomization.yaml").write_text(kust + "namePrefix: x-\n")
    with pytest.raises(KustomizeError, match="namePrefix"):
        kustomize_build(tmp_path / "k")
    # an object twice
    (tmp_path / "k" / "a.yaml").write_text("apiVersion: v1\nkind: Service\nmetadata: {name: s}\n")
    (tmp_path / "k" / "kustomization.yaml").write_text(kust + "resources: [a.yaml, a.yaml]\n")
    with pytest.raises(KustomizeError, match="twice"):
        kustomize_build(tmp_path / "k")


@pytest.mark.parametrize("version", VERSIONS)
def test_every_rendered_object_is_valid_against_the_kubernetes_schema(docs, version):
    # strict: a field the schema does not know is an error too (a typo is not silently ignored)
    for doc in docs:
        try:
            kubernetes_validate.validate(doc, version, strict=True)
        except kubernetes_validate.ValidationError as e:
            pytest.fail(f"{doc['kind']}/{doc['metadata']['name']} against {version}: {e}")


def test_the_schema_check_is_not_vacuous():
    docs = RENDERED["cpu"][0]
    for kind, name in (("Deployment", "fusion"), ("StatefulSet", "mapper")):
        dep = copy.deepcopy(of_kind(docs, kind)[name])
        dep["spec"]["replicas"] = "one"
        with pytest.raises(kubernetes_validate.ValidationError):
            kubernetes_validate.validate(dep, VERSIONS[-1], strict=True)
        dep = copy.deepcopy(of_kind(docs, kind)[name])
        container(dep)["envv"] = []
        with pytest.raises(kubernetes_validate.ValidationError):
            kubernetes_validate.validate(dep, VERSIONS[-1], strict=True)
    sts = copy.deepcopy(of_kind(docs, "StatefulSet")["mapper"])
    sts["spec"]["volumeClaimTemplates"][0]["spec"]["accessModes"] = "ReadWriteOnce"
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(sts, VERSIONS[-1], strict=True)
    hpa = copy.deepcopy(of_kind(docs, "HorizontalPodAutoscaler")["detector2d"])
    del hpa["spec"]["maxReplicas"]
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(hpa, VERSIONS[-1], strict=True)
    pdb = copy.deepcopy(of_kind(docs, "PodDisruptionBudget")["fusion"])
    pdb["spec"]["maxUnavailabel"] = 1
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(pdb, VERSIONS[-1], strict=True)
    policy = copy.deepcopy(of_kind(docs, "NetworkPolicy")["router"])
    policy["spec"]["ingress"][0]["from"][0]["podSelector"]["matchExpressions"][0]["values"] = "fusemap"
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(policy, VERSIONS[-1], strict=True)


def test_the_gpu_overlay_is_the_cpu_one_with_gpu_2d_workers_in_place_of_the_cpu_ones():
    def without(docs, name):
        return sorted((json.dumps(d, sort_keys=True) for d in docs if d["metadata"]["name"] != name))
    assert without(RENDERED["gpu"][0], "detector2d-gpu") == without(RENDERED["cpu"][0], "detector2d")
    assert "detector2d" not in workloads(RENDERED["gpu"][0]) and "detector2d-gpu" not in workloads(RENDERED["cpu"][0])


# --- against docker-compose.yml ------------------------------------------------------------------

def test_every_compose_service_has_a_deployment_with_its_command_and_environment():
    deployments = workloads(RENDERED["cpu"][0])                 # the CPU overlay is the compose stack
    scaled = hpa_targets(RENDERED["cpu"][0])
    hpas = {h["spec"]["scaleTargetRef"]["name"]: h for h in of_kind(RENDERED["cpu"][0], "HorizontalPodAutoscaler").values()}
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
        # a compose variable without a value is passed from the shell that runs compose (the ROS 2
        # bridge's robot settings): Kubernetes has no such shell, `kubectl set env` gives them there
        given = {k: str(v) for k, v in svc.get("environment", {}).items() if v is not None}
        assert env_of(dep) == given | K8S_OWN.get(name, {}), name
        # compose runs one of each partitioned service by default (`--scale` for more); Kubernetes two;
        # the autoscaled workers' compose replicas are within their autoscaler's range
        replicas = PARTITIONED_REPLICAS if name in PARTITIONED else svc.get("deploy", {}).get("replicas", 1)
        if name in scaled:
            assert hpas[name]["spec"]["minReplicas"] <= replicas <= hpas[name]["spec"]["maxReplicas"], name
        else:
            assert dep["spec"]["replicas"] == replicas, name


def test_autoscaled_deployments_leave_their_replicas_to_the_autoscaler(docs):
    """A replicas: on a Deployment an autoscaler owns resets it to that number at every apply."""
    deployments = of_kind(docs, "Deployment")
    scaled = hpa_targets(docs)
    assert scaled and scaled <= deployments.keys()
    for name in scaled:
        assert "replicas" not in deployments[name]["spec"], f"{name}: replicas set, but its autoscaler owns them"


def test_every_variable_set_is_a_fusemap_setting(docs):
    """Every variable a Deployment sets is read by a settings class, but the router's RUST_LOG
    (the eclipse/zenoh image's log filter: its refused logins, docs/security.md)."""
    known = {env_name(cls, f) for cls in SERVICE_SETTINGS.values() for f in cls.model_fields}
    for name, dep in workloads(docs).items():
        unknown = (set(env_of(dep)) | set(env_from(dep))) - known - ({"RUST_LOG"} if name == "router" else set())
        assert not unknown, f"{name} sets {sorted(unknown)}, which no settings class reads"


def test_selectors_match_their_pods(docs):
    deployments = workloads(docs)
    for name, dep in deployments.items():
        labels = pod_labels(dep)
        assert dep["spec"]["selector"]["matchLabels"].items() <= labels.items(), name
        others = [n for n, d in deployments.items() if n != name and selects(dep["spec"]["selector"], pod_labels(d))]
        assert not others, f"{name}'s selector also selects {others}"
    for name, svc in of_kind(docs, "Service").items():
        assert any(svc["spec"]["selector"].items() <= pod_labels(d).items()
                   for d in deployments.values()), f"Service {name} selects no Deployment's pods"


def test_the_router_and_the_api_are_services_on_the_ports_the_settings_name(docs):
    services, deployments = of_kind(docs, "Service"), of_kind(docs, "Deployment")
    endpoint = COMPOSE["services"]["fusion"]["environment"]["FUSEMAP_ZENOH_CONNECT"]   # tcp/router:7447
    host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
    assert host in services and [p["port"] for p in services[host]["spec"]["ports"]] == [int(port)]
    router_ports = {p["name"]: p["containerPort"] for p in container(deployments["router"])["ports"]}
    assert services[host]["spec"]["ports"][0]["targetPort"] in router_ports
    api_port = int(env_of(deployments["api"])["FUSEMAP_API_PORT"])
    assert [p["port"] for p in services["api"]["spec"]["ports"]] == [api_port]
    assert [p["containerPort"] for p in container(deployments["api"])["ports"]] == [api_port]


def claim_templates(docs: list[dict]) -> dict[str, dict]:
    """The StatefulSets' claim templates by name (a claim per instance: ``<name>-<pod>``)."""
    found = {}
    for sts in of_kind(docs, "StatefulSet").values():
        for c in sts["spec"].get("volumeClaimTemplates", []):
            assert c["metadata"]["name"] not in found
            found[c["metadata"]["name"]] = c
    return found


def test_the_compose_volumes_are_persistent_volume_claims_mounted_where_compose_mounts_them(docs, overlay):
    claims, templates, deployments = of_kind(docs, "PersistentVolumeClaim"), claim_templates(docs), workloads(docs)
    assert not claims.keys() & templates.keys()
    for name, svc in COMPOSE["services"].items():
        name = DETECTOR2D[overlay] if name == "detector2d" else name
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


def test_fusion_and_the_mapper_are_partitioned_over_instances_named_by_their_pods(docs):
    deployments = workloads(docs)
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
    governing = of_kind(docs, "Service")[sts["spec"]["serviceName"]]
    assert governing["spec"]["clusterIP"] == "None"
    assert governing["spec"]["selector"].items() <= pod_labels(sts).items()
    (template,) = sts["spec"]["volumeClaimTemplates"]
    assert template["metadata"]["name"] == "mapper-state" and "mapper-state" not in of_kind(docs, "PersistentVolumeClaim")
    assert sts["spec"]["persistentVolumeClaimRetentionPolicy"] == {"whenDeleted": "Retain", "whenScaled": "Retain"}
    # its state on its own claim: no {instance} (no other instance's folder is reachable there), so a
    # mapper taking over a lost one's job maps it again from the source
    state = env_of(sts)["FUSEMAP_STATE_DIR"]
    assert "{instance}" not in state
    settings = load(SERVICE_SETTINGS["mapper"], state_dir=state, instance="mapper-1")
    assert settings.peer_state_folder("mapper-0") is None
    mounts = {m["name"]: m["mountPath"] for m in container(sts)["volumeMounts"]}
    assert state.startswith(mounts["mapper-state"] + "/")
    assert not hpa_targets(docs) & {"fusion", "mapper"}


def test_every_workload_checks_its_own_service(docs):
    """Each pod's probes ask whether its own service's instance is alive (compose's health check)."""
    for name, dep in workloads(docs).items():
        c = container(dep)
        for probe in ("startupProbe", "livenessProbe", "readinessProbe"):
            command = c.get(probe, {}).get("exec", {}).get("command", [])
            if command[:3] == ["python", "-m", "fusemap.runtime.health"]:
                assert command[3:] == [name.removesuffix("-gpu")], (name, probe, command)
            if name in COMPOSE["services"] and command and name != "router" and command[0] == "python":
                assert ["CMD", *command] == COMPOSE["services"][name]["healthcheck"]["test"], (name, probe)


def test_the_router_config_map_is_generated_from_the_committed_router_configuration(overlay):
    docs, renamed = RENDERED[overlay]
    text = ROUTER_JSON5.read_text()
    (cm,) = of_kind(docs, "ConfigMap").values()
    assert cm["data"] == {"router.json5": text}
    # named by its content, so a new router.json5 is a new ConfigMap and the router rolls
    assert cm["metadata"]["name"] == renamed["fusemap-zenoh-router"] == \
        "fusemap-zenoh-router-" + configmap_hash("fusemap-zenoh-router", {"router.json5": text})
    router = of_kind(docs, "Deployment")["router"]
    (volume,) = [v for v in router["spec"]["template"]["spec"]["volumes"] if "configMap" in v]
    assert volume["configMap"]["name"] == cm["metadata"]["name"]
    mount = next(m for m in container(router)["volumeMounts"] if m["name"] == volume["name"])
    assert mount == {"name": volume["name"], "mountPath": "/etc/zenoh/router.json5", "subPath": "router.json5", "readOnly": True}
    assert container(router)["args"][:2] == ["--config", "/etc/zenoh/router.json5"]
    # nothing names the ConfigMap by its ungenerated name (a reference the renaming would miss)
    assert '"fusemap-zenoh-router"' not in json.dumps(docs)


def test_detector_workers_scale_on_the_dispatch_queue_the_fusion_service_exports(docs, overlay):
    deployments, hpas = of_kind(docs, "Deployment"), of_kind(docs, "HorizontalPodAutoscaler")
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
    assert scaled == {DETECTOR2D[overlay]: "detector2d", "detector3d": "detector3d"}


def test_gpu_workers_run_on_gpu_nodes_with_the_cuda_provider():
    gpu = workloads(RENDERED["gpu"][0])["detector2d-gpu"]
    cpu = workloads(RENDERED["cpu"][0])["detector2d"]
    pod = gpu["spec"]["template"]["spec"]
    assert pod["nodeSelector"] == {"nvidia.com/gpu.present": "true"}
    assert container(gpu)["resources"]["limits"]["nvidia.com/gpu"] == 1
    assert container(gpu)["command"] == container(cpu)["command"]
    env, cpu_env = env_of(gpu), env_of(cpu)
    assert {k: v for k, v in env.items() if k != "FUSEMAP_DETECTOR2D_PROVIDERS"} == cpu_env
    providers = load(Detector2DSettings, detector2d_providers=env["FUSEMAP_DETECTOR2D_PROVIDERS"]).providers()
    assert providers == ["CUDAExecutionProvider", "CPUExecutionProvider"]
    for overlay in OVERLAYS:                                                # nobody else asks for a GPU
        for name, dep in workloads(RENDERED[overlay][0]).items():
            if name != "detector2d-gpu":
                assert "nvidia.com/gpu" not in container(dep).get("resources", {}).get("limits", {})
                assert "nodeSelector" not in dep["spec"]["template"]["spec"]


# --- operating it: security contexts, disruption budgets, network policies ------------------------

def test_every_pod_meets_the_restricted_pod_security_standard(docs):
    """The "restricted" profile's pod and container rules (so the namespace can enforce it), the
    router included: non-root, no privilege escalation, no capabilities, the runtime's seccomp
    profile, and only the volume types it allows."""
    allowed_volumes = {"configMap", "secret", "persistentVolumeClaim", "emptyDir", "projected", "downwardAPI", "ephemeral", "csi"}
    for name, dep in workloads(docs).items():
        pod = dep["spec"]["template"]["spec"]
        ctx = pod.get("securityContext", {})
        assert ctx.get("runAsNonRoot") is True and ctx.get("runAsUser", 0) != 0, name
        assert ctx.get("seccompProfile", {}).get("type") in {"RuntimeDefault", "Localhost"}, name
        assert not {k for k in ("hostNetwork", "hostPID", "hostIPC") if pod.get(k)}, name
        for vol in pod.get("volumes", []):
            assert set(vol) - {"name"} <= allowed_volumes, (name, vol)
        for c in pod["containers"] + pod.get("initContainers", []):
            csc = c.get("securityContext", {})
            assert csc.get("allowPrivilegeEscalation") is False, (name, c["name"])
            assert csc.get("capabilities", {}).get("drop") == ["ALL"] and not csc["capabilities"].get("add"), (name, c["name"])
            assert not csc.get("privileged") and csc.get("runAsUser", 1) != 0 and csc.get("runAsNonRoot", True), (name, c["name"])
            assert not any(p.get("hostPort") for p in c.get("ports", [])), (name, c["name"])


def replicas_of(docs: list[dict], workload: dict) -> int:
    """How many pods a workload runs at least: its replicas, or its autoscaler's minimum."""
    hpas = {h["spec"]["scaleTargetRef"]["name"]: h for h in of_kind(docs, "HorizontalPodAutoscaler").values()}
    name = workload["metadata"]["name"]
    return hpas[name]["spec"]["minReplicas"] if name in hpas else workload["spec"].get("replicas", 1)


def test_disruption_budgets_let_drains_go_on_one_pod_at_a_time(docs, overlay):
    """A budget for every workload that runs several pods or is autoscaled (fusion, the mapper, the
    detector workers): one pod at a time, and never one that stops a drain for good. The
    singletons (the router, the coordinator, the API, the source) have none: for one pod a budget
    either forbids every eviction (a drain then waits for a person) or allows it (no budget)."""
    pdbs, deployments = of_kind(docs, "PodDisruptionBudget"), workloads(docs)
    covered = {}
    for pdb_name, pdb in pdbs.items():
        selected = [n for n, d in deployments.items() if selects(pdb["spec"]["selector"], pod_labels(d))]
        assert len(selected) == 1, f"PodDisruptionBudget {pdb_name} selects {selected}"
        covered[selected[0]] = pdb
        # maxUnavailable (not minAvailable): it holds at any number of replicas, and never blocks
        assert pdb["spec"].get("maxUnavailable") == 1 and "minAvailable" not in pdb["spec"], pdb_name
        assert pdb["spec"].get("unhealthyPodEvictionPolicy") == "AlwaysAllow", pdb_name
    several = {n for n, d in deployments.items() if n in hpa_targets(docs) or replicas_of(docs, d) > 1}
    assert covered.keys() == several, f"budgets for {sorted(covered)}, several pods: {sorted(several)}"
    assert {"fusion", "mapper", "detector3d", DETECTOR2D[overlay]} <= several
    assert not covered.keys() & {"router", "coordinator", "api", "source"}


def ingress_allowed(docs: list[dict], source: dict[str, str] | None, target: dict, port: int) -> bool:
    """Whether NetworkPolicies let a pod (its labels; None: from another namespace or outside the
    cluster) open a TCP connection to ``port`` of ``target``'s pods, as Kubernetes decides it: a pod
    no Ingress policy selects takes anything; one that some do, what any of them allows."""
    labels = pod_labels(target)
    policies = [p for p in of_kind(docs, "NetworkPolicy").values()
                if "Ingress" in p["spec"].get("policyTypes", ["Ingress"]) and selects(p["spec"]["podSelector"], labels)]
    if not policies:
        return True
    for p in policies:
        for rule in p["spec"].get("ingress", []):
            ports_ok = "ports" not in rule or any(
                r.get("protocol", "TCP") == "TCP" and r.get("port") in (None, port) for r in rule["ports"])
            peers = rule.get("from")
            assert all(set(peer) <= {"podSelector"} for peer in peers or []), "a peer this test does not evaluate"
            from_ok = peers is None or (source is not None and any(selects(peer["podSelector"], source) for peer in peers))
            if ports_ok and from_ok:
                return True
    return False


def test_network_policies_let_only_the_roles_pods_reach_the_router_and_anyone_the_api(docs):
    deployments = workloads(docs)
    router_port = container(deployments["router"])["ports"][0]["containerPort"]
    api_port = container(deployments["api"])["ports"][0]["containerPort"]
    # the roles' pods: every workload that connects to the bus
    clients = {n for n, d in deployments.items() if "FUSEMAP_ZENOH_CONNECT" in env_of(d)}
    assert clients == set(deployments) - {"router"}
    strangers = {"another app": {"app.kubernetes.io/name": "shop"},
                 "a fusemap pod of no role": {"app.kubernetes.io/name": "fusemap", "app.kubernetes.io/component": "debug"},
                 "a role's name on another app": {"app.kubernetes.io/name": "shop", "app.kubernetes.io/component": "fusion"},
                 "another namespace or outside": None}
    router = deployments["router"]
    for name in clients:
        assert ingress_allowed(docs, pod_labels(deployments[name]), router, router_port), f"{name} cannot reach the router"
    for what, labels in strangers.items():
        assert not ingress_allowed(docs, labels, router, router_port), f"{what} reaches the router"
    assert not ingress_allowed(docs, pod_labels(deployments["fusion"]), router, 8000)     # its REST port: loopback only
    # the API from anywhere on its port (clients, an Ingress, Prometheus scraping /metrics), nothing else
    for labels in [*strangers.values(), pod_labels(deployments["fusion"])]:
        assert ingress_allowed(docs, labels, deployments["api"], api_port)
        assert not ingress_allowed(docs, labels, deployments["api"], api_port + 1)
    # the scrape target: the API's pods, on the port the policy opens
    scraped = {n for n, d in deployments.items() if d["spec"]["template"]["metadata"].get("annotations", {}).get("prometheus.io/scrape") == "true"}
    assert scraped == {"api"}
    assert int(deployments["api"]["spec"]["template"]["metadata"]["annotations"]["prometheus.io/port"]) == api_port
    # every other FuseMap pod listens on nothing: no one may connect to it
    for name, dep in deployments.items():
        if name not in {"router", "api"}:
            assert not container(dep).get("ports"), name
            for labels in [*strangers.values(), pod_labels(router)]:
                assert not ingress_allowed(docs, labels, dep, 7447), f"{name} is reachable"
