"""deploy/: the Kubernetes manifests against Kubernetes' own schemas, and the numbers that must agree
across layers (nginx, compose, k8s, the image, the service's settings) checked against each other.
The running deployment is tested by `make deploy-test` (deploy/rollout_check.py)."""

import re
import shutil
import subprocess
from pathlib import Path

import kubernetes_validate
import pytest
import yaml

from service.settings import Settings

ROOT = Path(__file__).resolve().parent.parent
DEPLOY = ROOT / "deploy"
K8S_VERSION = "1.30"
S = Settings()


def _docs(name: str) -> list[dict]:
    return [d for d in yaml.safe_load_all((DEPLOY / "k8s" / name).read_text()) if d]


def _nginx() -> str:
    return re.sub(r"#.*", "", (DEPLOY / "nginx.conf").read_text())


def _directive(conf: str, name: str) -> list[str]:
    return re.findall(rf"^\s*{name}\s+([^;]+);", conf, re.M)


def _location(conf: str, match: str) -> str:
    """The body of ``location <match> { ... }`` (no nested blocks in ours)."""
    m = re.search(r"location\s+" + re.escape(match) + r"\s*\{([^}]*)\}", conf)
    assert m, f"no location {match}"
    return m.group(1)


def _seconds(v: str) -> float:
    m = re.fullmatch(r"(\d+(?:\.\d+)?)(ms|s|m)?", v.strip())
    assert m, v
    return float(m[1]) * {"ms": 1e-3, "s": 1, "m": 60, None: 1}[m[2]]


@pytest.mark.parametrize("name", sorted(p.name for p in (DEPLOY / "k8s").glob("*.yaml")))
def test_manifest_is_valid_for_kubernetes(name):
    for doc in _docs(name):
        kubernetes_validate.validate(doc, K8S_VERSION, strict=True)


def test_the_validator_rejects_a_broken_manifest():
    doc = _docs("deployment.yaml")[0]
    doc["spec"]["template"]["spec"]["containers"][0]["readinessProbe"]["httpGet"]["port"] = {"bad": 1}
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(doc, K8S_VERSION, strict=True)
    doc = _docs("deployment.yaml")[0]
    doc["spec"]["template"]["spec"]["containers"][0]["livenessProb"] = {}  # a typo: strict mode refuses it
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(doc, K8S_VERSION, strict=True)


def _env(container: dict) -> dict[str, str]:
    return {e["name"]: e["value"] for e in container.get("env", [])}


@pytest.mark.parametrize("name", ["deployment.yaml", "deployment-gpu.yaml"])
def test_deployment_probes_grace_and_security(name):
    (dep,) = _docs(name)
    pod = dep["spec"]["template"]["spec"]
    (c,) = pod["containers"]
    env = _env(c)
    assert c["readinessProbe"]["httpGet"]["path"] == "/readyz"
    assert c["livenessProbe"]["httpGet"]["path"] == "/healthz"
    assert c["startupProbe"]["periodSeconds"] * c["startupProbe"]["failureThreshold"] >= 60
    # preStop sleep + drain + graceful shutdown must end before the kubelet's SIGKILL.
    (sleep_s,) = [int(x) for x in c["lifecycle"]["preStop"]["exec"]["command"][1:]]
    drain = float(env.get("DBSTEREO_DRAIN_DELAY_S", S.drain_delay_s))
    graceful = float(env.get("DBSTEREO_GRACEFUL_TIMEOUT_S", S.graceful_timeout_s))
    assert sleep_s + drain + graceful < pod["terminationGracePeriodSeconds"]
    # Readiness turns 503 at the drain: the probe must see it within the drain delay.
    rp = c["readinessProbe"]
    assert rp["periodSeconds"] * rp["failureThreshold"] <= drain + sleep_s
    # Non-root, the image's uid, nothing writable but the /tmp volume.
    assert pod["securityContext"]["runAsNonRoot"] is True
    assert pod["securityContext"]["runAsUser"] == 10001
    assert "--uid 10001" in (ROOT / "Dockerfile").read_text()
    assert c["securityContext"]["readOnlyRootFilesystem"] is True
    assert c["securityContext"]["allowPrivilegeEscalation"] is False
    writable = {m["mountPath"] for m in c["volumeMounts"] if not m.get("readOnly")}
    assert writable == {"/tmp"}
    if name == "deployment.yaml":  # the rigs come read-only from a ConfigMap, where the service reads them
        rigs = next(m for m in c["volumeMounts"] if m["name"] == "rigs")
        assert rigs["readOnly"] is True and env["DBSTEREO_RIGS_DIR"] == rigs["mountPath"]
        assert next(v for v in pod["volumes"] if v["name"] == "rigs")["configMap"]["name"] == "dbstereo-rigs"
    assert str(Path(env.get("DBSTEREO_TENSORRT_CACHE_DIR", S.tensorrt_cache_dir))).startswith("/tmp/")
    assert int(env.get("DBSTEREO_KEEP_ALIVE_S", S.keep_alive_s)) > _seconds(_directive(_nginx(), "keepalive_timeout")[0])


def test_cpu_deployment_requests_equal_limits_and_match_the_thread_sizing():
    (dep,) = _docs("deployment.yaml")
    (c,) = dep["spec"]["template"]["spec"]["containers"]
    assert c["resources"]["requests"]["cpu"] == c["resources"]["limits"]["cpu"] == "2"
    assert "nvidia.com/gpu" not in c["resources"]["limits"]
    (gpu,) = _docs("deployment-gpu.yaml")
    (g,) = gpu["spec"]["template"]["spec"]["containers"]
    assert g["resources"]["limits"]["nvidia.com/gpu"] == 1
    assert "CUDAExecutionProvider" in _env(g)["DBSTEREO_PROVIDERS"]


def _mib(quantity: str) -> float:
    number, unit = re.fullmatch(r"(\d+(?:\.\d+)?)\s*([A-Za-z]*)", str(quantity)).groups()
    return float(number) * {"Gi": 1024, "g": 1024, "Mi": 1, "m": 1, "": 1 / 2**20}[unit]


def test_memory_limits_hold_the_measured_peak():
    """bench/results/memory.json (python -m bench.memory --record): the service's peak resident set
    with a largest-size pair in every shipped model at once; the CPU pod and each compose replica
    must allow it with 10 % to spare, or the kernel kills the worker mid-request."""
    import json

    peak = json.loads((ROOT / "bench/results/memory.json").read_text())["peak_rss_mib"]
    (dep,) = _docs("deployment.yaml")
    (c,) = dep["spec"]["template"]["spec"]["containers"]
    compose = yaml.safe_load((DEPLOY / "compose.yaml").read_text())
    limits = [_mib(c["resources"]["limits"]["memory"])]
    limits += [_mib(svc["mem_limit"]) for svc in compose["services"].values() if "mem_limit" in svc]
    assert len(limits) >= 2
    for limit in limits:
        assert limit >= 1.1 * peak, (limit, peak)


def test_service_pdb_and_hpa_select_the_deployment():
    (dep,) = _docs("deployment.yaml")
    labels = dep["spec"]["template"]["metadata"]["labels"]
    (svc,) = _docs("service.yaml")
    (pdb,) = _docs("pdb.yaml")
    (hpa,) = _docs("hpa.yaml")
    assert svc["spec"]["selector"].items() <= labels.items()
    assert pdb["spec"]["selector"]["matchLabels"].items() <= labels.items()
    assert pdb["spec"]["minAvailable"] < hpa["spec"]["minReplicas"] <= hpa["spec"]["maxReplicas"]
    assert hpa["spec"]["scaleTargetRef"]["name"] == dep["metadata"]["name"]
    port = dep["spec"]["template"]["spec"]["containers"][0]["ports"][0]
    assert svc["spec"]["ports"][0]["targetPort"] == port["name"]


def test_nginx_limits_agree_with_the_service_settings():
    conf = _nginx()
    (body,) = _directive(conf, "client_max_body_size")
    assert body.strip().lower() == f"{S.max_body_bytes // (1024 * 1024)}m"
    # nginx waits for an answer longer than the service's own deadline, so the service's 504 wins.
    assert _seconds(_directive(conf, "proxy_read_timeout")[0]) > S.request_timeout_ms / 1000
    assert _seconds(_directive(conf, "client_header_timeout")[0]) == S.header_timeout_s
    assert _seconds(_directive(conf, "client_body_timeout")[0]) == S.body_timeout_s
    # Upstream keep-alive closes before the service's, so nginx never reuses a socket it closed.
    assert _seconds(_directive(conf, "keepalive_timeout")[0]) < S.keep_alive_s
    root = _location(conf, "/")
    nxt = _directive(root, "proxy_next_upstream")[0].split()
    assert "non_idempotent" in nxt and "error" in nxt
    assert int(_directive(root, "proxy_next_upstream_tries")[0]) == 2


def test_nginx_passes_the_stream_upgrade_and_outwaits_the_idle_close():
    """/v1/stream: Upgrade and Connection passed to the replica, HTTP/1.1, unbuffered; nginx
    waits longer than the service's idle close, so an idle session ends with the service's 1000;
    a replica's 503 to the upgrade (draining, full) is tried on the other one."""
    loc = _location(_nginx(), "= /v1/stream")
    headers = {h.split()[0]: h.split(None, 1)[1] for h in _directive(loc, "proxy_set_header")}
    assert headers["Upgrade"] == "$http_upgrade" and headers["Connection"].strip('"') == "upgrade"
    assert _directive(loc, "proxy_http_version") == ["1.1"] and _directive(loc, "proxy_buffering") == ["off"]
    assert _seconds(_directive(loc, "proxy_read_timeout")[0]) > S.stream_idle_s
    assert "http_503" in _directive(loc, "proxy_next_upstream")[0].split()


def test_nginx_upstreams_are_the_compose_replicas_on_loopback():
    compose = yaml.safe_load((DEPLOY / "compose.yaml").read_text())
    ports = sorted(int(s["environment"]["DBSTEREO_PORT"]) for n, s in compose["services"].items() if n != "nginx")
    upstream_ports = sorted(int(p) for p in re.findall(r"^\s*server\s+127\.0\.0\.1:(\d+)", _nginx(), re.M))
    assert upstream_ports == ports == [8001, 8002]
    for name, s in compose["services"].items():
        assert s["network_mode"] == "host"
        if name != "nginx":
            assert s["environment"]["DBSTEREO_HOST"] == "127.0.0.1"
            assert _seconds(s["stop_grace_period"]) > S.drain_delay_s + S.graceful_timeout_s
            assert s["read_only"] is True
    (listen,) = _directive(_nginx(), "listen")
    assert listen.strip().startswith("127.0.0.1:")
    # rollout_check waits out nginx's fail_timeout before stopping the next replica.
    fail = max(_seconds(m) for m in re.findall(r"fail_timeout=(\w+)", _nginx()))
    text = (DEPLOY / "rollout_check.py").read_text()
    assert float(re.search(r"LB_READMIT_S = ([\d.]+)", text)[1]) > fail


@pytest.mark.skipif(shutil.which("nginx") is None, reason="nginx is not installed (.ci/run installs nginx-light)")
def test_nginx_accepts_the_configuration(tmp_path):
    r = subprocess.run(["nginx", "-t", "-p", str(tmp_path), "-c", str(DEPLOY / "nginx.conf")],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


def test_dockerignore_sends_only_what_the_dockerfile_copies():
    allowed = {line[1:].rstrip("/") for line in (ROOT / ".dockerignore").read_text().splitlines()
               if line.startswith("!")}
    copied = set()
    for line in (ROOT / "Dockerfile").read_text().splitlines():
        m = re.match(r"COPY (?!--from)(.+) \S+$", line)
        if m:
            copied |= {p.rstrip("/") for p in m[1].split()}
    assert copied == allowed
    # The final stage carries no installer.
    final = (ROOT / "Dockerfile").read_text().rsplit("\nFROM ", 1)[1]
    assert "pip install" not in final and "COPY --from=build /opt/venv /opt/venv" in final
