#!/usr/bin/env python3
"""`make deploy-check`: everything under deploy/ that can be proved without a Docker engine or a
Kubernetes cluster. Started by deploy/check/run.sh, which installs the tools and passes their
paths in PROMTOOL, KUBECTL, HADOLINT and DOCKER_COMPOSE.

Each check prints `ok` or `FAIL` with its name; the last line is `deploy-check: N passed, M failed`.
"""

from __future__ import annotations

import fnmatch
import http.server
import json
import os
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
import traceback
from pathlib import Path

import kubernetes_validate
import yaml

ROOT = Path(__file__).resolve().parents[2]
DEPLOY = ROOT / "deploy"
K8S = DEPLOY / "k8s"
TOOLS = {k: os.environ.get(k, "") for k in ("PROMTOOL", "KUBECTL", "HADOLINT", "DOCKER_COMPOSE")}
OFFLINE = os.environ.get("DRSC_DEPLOY_CHECK_OFFLINE") == "1"
# Kubernetes versions the manifests must be valid for: the oldest still common, and the newest
# schema kubernetes-validate ships.
K8S_VERSIONS = ["1.29.0", kubernetes_validate.utils.latest_version()]

# The serving contract (issue 3): `drsc serve` flags as environment variables, and metric names.
CONTRACT_ENV = {
    "DRSC_LISTEN", "DRSC_WORKERS", "DRSC_THREADS", "DRSC_DEVICE", "DRSC_MODEL", "DRSC_PRESET",
    "DRSC_QUEUE_CAPACITY", "DRSC_MAX_BATCH", "DRSC_BATCH_DELAY_MS", "DRSC_REQUEST_TIMEOUT",
    "DRSC_DRAIN_TIMEOUT", "DRSC_LOG_FORMAT",
    # request limits of issue 3 (--max-body-mb, --max-pixels, --max-frames)
    "DRSC_MAX_BODY_MB", "DRSC_MAX_PIXELS", "DRSC_MAX_FRAMES",
    # bounded memory and access control of issue 13
    "DRSC_MAX_INFLIGHT_PIXELS", "DRSC_MAX_WS_SESSIONS", "DRSC_WS_MAX_SESSION_MB",
    "DRSC_API_KEYS_FILE", "DRSC_TLS_CERT", "DRSC_TLS_KEY", "DRSC_CORS_ORIGINS",
}
COUNTERS = {"drsc_http_requests_total", "drsc_gs_frames_total", "drsc_worker_restarts_total"}
GAUGES = {"drsc_queue_depth", "drsc_ready"}
HISTOGRAMS = {
    "drsc_http_request_duration_seconds", "drsc_queue_wait_seconds", "drsc_batch_size",
    "drsc_network_call_seconds",
}
SERIES = COUNTERS | GAUGES | {h + s for h in HISTOGRAMS for s in ("_bucket", "_sum", "_count")}
RUNTIME_UID = 10001
PORT = 8080
HEALTH_LIVE, HEALTH_READY = "/v2/health/live", "/v2/health/ready"

results: list[tuple[str, bool]] = []


def check(name):
    """Decorator: runs the function as one named check, recording pass/fail."""

    def wrap(fn):
        try:
            note = fn()
            results.append((name, True))
            print(f"ok    {name}" + (f" ({note})" if note else ""), flush=True)
        except Exception as e:  # noqa: BLE001 - every failure is reported, then the next check
            results.append((name, False))
            msg = str(e) or type(e).__name__
            print(f"FAIL  {name}: {msg}", flush=True)
            if os.environ.get("DRSC_DEPLOY_CHECK_DEBUG"):
                traceback.print_exc()
        return fn

    return wrap


def run(*cmd, input=None, cwd=None, check_rc=True) -> subprocess.CompletedProcess:
    p = subprocess.run(cmd, input=input, cwd=cwd, capture_output=True, text=True)
    if check_rc and p.returncode != 0:
        raise AssertionError(f"{' '.join(map(str, cmd))} exited {p.returncode}:\n{p.stdout}{p.stderr}")
    return p


def disk_used(path: Path) -> int:
    """Bytes allocated under path (st_blocks: sparse files count for what they hold)."""
    total = 0
    for d, _, files in os.walk(path):
        for f in files:
            try:
                total += os.lstat(os.path.join(d, f)).st_blocks * 512
            except FileNotFoundError:
                pass
    return total


def run_disk_bounded(cmd, limit_mb: int) -> subprocess.CompletedProcess:
    """Runs cmd with a private TMPDIR and fails (killing it) once its files there exceed limit_mb."""
    with tempfile.TemporaryDirectory() as tmp:
        env = dict(os.environ, TMPDIR=tmp)
        with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
            proc = subprocess.Popen(cmd, stdout=out, stderr=err, text=True, env=env)
            peak = 0
            while proc.poll() is None:
                peak = max(peak, disk_used(Path(tmp)))
                if peak > limit_mb << 20:
                    proc.kill()
                    proc.wait()
                    raise AssertionError(f"{' '.join(cmd)} wrote over {limit_mb} MB of temporary files (a download?)")
                time.sleep(0.25)
            out.seek(0)
            err.seek(0)
            p = subprocess.CompletedProcess(cmd, proc.returncode, out.read(), err.read())
    if p.returncode != 0:
        raise AssertionError(f"{' '.join(cmd)} exited {p.returncode}:\n{p.stdout}{p.stderr}")
    return p


def expect(cond, msg):
    if not cond:
        raise AssertionError(msg)


def metric_names(expr: str) -> set[str]:
    return set(re.findall(r"\bdrsc_[a-z_]+\b", expr))


def promql_ok(exprs: dict[str, str]) -> None:
    """Every expression parses (promtool check rules on a generated recording-rule file)."""
    rules = {"groups": [{"name": "check", "rules": [{"record": f"check:{k}", "expr": v} for k, v in exprs.items()]}]}
    with tempfile.NamedTemporaryFile("w", suffix=".yml") as f:
        yaml.safe_dump(rules, f)
        f.flush()
        run(TOOLS["PROMTOOL"], "check", "rules", f.name)


def parse_duration(s) -> float:
    m = re.fullmatch(r"(\d+)(ms|s|m|h)?", str(s))
    expect(m, f"bad duration {s!r}")
    return int(m.group(1)) * {"ms": 0.001, "s": 1, "m": 60, "h": 3600, None: 1}[m.group(2)]


# ---------------------------------------------------------------------------------------------
# Dockerfiles
# ---------------------------------------------------------------------------------------------

def dockerfile(name: str) -> list[tuple[str, str]]:
    """(instruction, arguments) pairs, continuation lines joined, comments dropped."""
    text = (DEPLOY / name).read_text()
    text = re.sub(r"\\\n", " ", "\n".join(l for l in text.splitlines() if not l.lstrip().startswith("#")))
    out = []
    for line in text.splitlines():
        if line.strip():
            ins, _, args = line.strip().partition(" ")
            out.append((ins.upper(), args.strip()))
    return out


def dockerignored(path: str) -> bool:
    """Docker's .dockerignore rule: the last pattern matching the path or one of its parent
    directories decides; `!PATTERN` re-includes."""
    pats = [l.strip() for l in (ROOT / ".dockerignore").read_text().splitlines()
            if l.strip() and not l.startswith("#")]
    parts = Path(path).parts
    prefixes = ["/".join(parts[: i + 1]) for i in range(len(parts))]
    ignored = False
    for pat in pats:
        neg = pat.startswith("!")
        pat = pat.lstrip("!").strip("/")
        if any(fnmatch.fnmatchcase(p, pat) for p in prefixes):
            ignored = not neg
    return ignored


@check("hadolint: deploy/Dockerfile.cpu, deploy/Dockerfile.cuda (any finding fails)")
def _():
    run(TOOLS["HADOLINT"], "--no-color", "--failure-threshold", "style",
        str(DEPLOY / "Dockerfile.cpu"), str(DEPLOY / "Dockerfile.cuda"))


@check("hadolint rejects a bad Dockerfile (the linter really runs)")
def _():
    p = run(TOOLS["HADOLINT"], "--no-color", "-", input="FROM debian\nRUN apt-get install curl\n", check_rc=False)
    expect(p.returncode != 0 and "DL3006" in p.stdout, f"hadolint accepted it: {p.stdout}")


for _variant, _setup, _make in (("cpu", "scripts/setup-libtorch.sh", "make build"),
                                ("cuda", "scripts/setup-libtorch-cuda.sh", "make build-cuda")):

    @check(f"Dockerfile.{_variant}: builder runs {_setup} and `{_make}`; runtime is slim, non-root, "
           f"EXPOSE {PORT}, HEALTHCHECK on {HEALTH_LIVE}")
    def _(variant=_variant, setup=_setup, make=_make):
        ins = dockerfile(f"Dockerfile.{variant}")
        froms = [i for i, (k, _) in enumerate(ins) if k == "FROM"]
        expect(len(froms) == 2, "expected two stages (builder, runtime)")
        builder, runtime = ins[froms[0]:froms[1]], ins[froms[1]:]
        expect(" AS builder" in builder[0][1] and runtime[0][1].split()[0].endswith("-slim"), "stages")
        runs = " ".join(a for k, a in builder if k == "RUN")
        expect(f"bash {setup}" in runs and make in runs, f"builder does not run {setup} / {make}")
        if variant == "cuda":
            # The set-up script resolves with a pip in a venv: Debian needs python3-venv for it.
            expect("python3-venv" in runs, "builder does not install python3-venv (the CUDA set-up needs a venv)")
        rt = {k: a for k, a in runtime}
        expect(rt.get("USER", "").split(":")[0] == str(RUNTIME_UID), "runtime USER is not 10001")
        expect(rt.get("EXPOSE") == str(PORT), "EXPOSE")
        expect("drsc-healthcheck" in rt.get("HEALTHCHECK", ""), "HEALTHCHECK")
        envs = " ".join(a for k, a in runtime if k == "ENV")
        expect(f"DRSC_LISTEN=0.0.0.0:{PORT}" in envs, "DRSC_LISTEN=0.0.0.0:8080 not set")
        for var in re.findall(r"(DRSC_[A-Z_]+)=", envs):
            expect(var in CONTRACT_ENV, f"{var} is not a `drsc serve` variable")
        expect(rt.get("ENTRYPOINT") == '["/usr/local/bin/drsc"]' and rt.get("CMD") == '["serve"]', "ENTRYPOINT/CMD")
        # What the runtime copies from the build context must exist and not be .dockerignore'd.
        for k, a in ins:
            if k == "COPY" and "--from=" not in a:
                for src in a.split()[:-1]:
                    expect((ROOT / src).exists(), f"COPY {src}: missing")
                    expect(not dockerignored(src), f"COPY {src}: excluded by .dockerignore")
        # libtorch goes to the path the binary's rpath will name (build.rs embeds the lib dir).
        lib = "/opt/libtorch/lib" if variant == "cpu" else "/opt/libtorch-cuda/torch/lib"
        copies = [a for k, a in runtime if k == "COPY" and "--from=builder" in a]
        expect(any(a.split()[-2].rstrip("/") == lib for a in copies), f"runtime does not copy {lib}")
        benv = " ".join(a for k, a in builder if k == "ENV")
        want = "LIBTORCH=/opt/libtorch " if variant == "cpu" else "LIBTORCH_CUDA_DIR=/opt/libtorch-cuda "
        expect(want in benv + " ", f"builder ENV lacks {want.strip()}")


@check(".dockerignore keeps build outputs and local libtorch out of the build context")
def _():
    for p in ("target", ".libtorch", ".libtorch-cuda", ".deploy-tools", ".git", "deploy/k8s/base/hpa.yaml"):
        expect(dockerignored(p), f"{p} is sent to the Docker daemon")
    for p in ("src", "Cargo.toml", "Cargo.lock", "build.rs", "Makefile", "scripts/setup-libtorch.sh",
              "scripts/setup-libtorch-cuda.sh", "deploy/healthcheck.sh", "models/default.safetensors"):
        expect(not dockerignored(p), f"{p} is excluded but the build needs it")


def ldd(binary: Path) -> dict[str, str]:
    out = run("ldd", str(binary)).stdout
    libs = {}
    for line in out.splitlines():
        m = re.match(r"\s*(\S+)\s+=>\s+(.*?)\s+\(0x", line)
        if m:
            libs[m.group(1)] = m.group(2)
        elif "not found" in line:
            libs[line.split()[0]] = "not found"
    return libs


# Packages of debian:bookworm-slim that the binary may take libraries from: glibc, libgcc, and
# libstdc++ (apt depends on it, so every Debian image has it).
SLIM_PACKAGES = {"libc6", "libgcc-s1", "libstdc++6"}


def from_slim(path: str) -> bool:
    """Whether the library at `path` belongs to one of SLIM_PACKAGES (dpkg -S)."""
    for p in (path, str(Path(path).resolve())):
        r = subprocess.run(["dpkg", "-S", p], capture_output=True, text=True)
        if r.returncode == 0:
            return r.stdout.split(":")[0] in SLIM_PACKAGES
    return False


@check("CPU runtime image: every library the binary loads is in libtorch's lib dir or in Debian slim")
def _():
    cands = [ROOT / "target/release/drsc", ROOT / "target/debug/drsc"]
    binary = next((c for c in cands if c.exists()), None)
    if not binary and not os.environ.get("DRSC_DEPLOY_CHECK_REQUIRE_BINARY"):
        return "skipped: no target/{release,debug}/drsc yet (make test builds it first)"
    expect(binary, "no target/{release,debug}/drsc: `cargo test` should have built it")
    libdir = (ROOT / ".libtorch/lib").resolve()
    libs = ldd(binary)
    need = []
    for name, path in libs.items():
        expect(path != "not found", f"{name} not found")
        if Path(path).resolve().parent == libdir:
            need.append(name)
        else:
            expect(from_slim(path), f"{name} comes from {path}: neither libtorch's nor Debian slim's")
    need.sort()
    have = sorted(p.name for p in libdir.iterdir() if p.name != "libtorch.so")
    expect(need == have, f"libtorch lib dir {have} != what the binary loads {need}")
    return f"{binary.relative_to(ROOT)}: {', '.join(need)}"


@check("CUDA build (when built here by `make build-cuda`): links libtorch_cuda.so, all libraries resolve")
def _():
    binary = ROOT / "target/cuda/release/drsc"
    if not binary.exists():
        return "skipped: no target/cuda/release/drsc (needs the 4 GB CUDA libtorch; see README)"
    needed = re.findall(r"\(NEEDED\).*\[(.*)\]", run("readelf", "-d", str(binary)).stdout)
    expect("libtorch_cuda.so" in needed, f"libtorch_cuda.so not NEEDED ({needed}): --as-needed dropped it")
    libs = ldd(binary)
    missing = [n for n, p in libs.items() if p == "not found"]
    expect(not missing, f"unresolved: {missing}")
    # The image copies DIR/torch/lib and DIR/nvidia: everything else must be Debian slim's.
    top = (ROOT / ".libtorch-cuda").resolve()
    for name, path in libs.items():
        inside = Path(path).resolve().is_relative_to(top)
        expect(inside or from_slim(path), f"{name} comes from {path}: not in the CUDA image")
    return f"{len(libs)} libraries, libtorch_cuda.so among them, all from .libtorch-cuda or Debian slim"


@check(f"healthcheck.sh: 0 on HTTP 200 from {HEALTH_LIVE}, 1 on 503 and when nothing listens (127.0.0.1)")
def _():
    class H(http.server.BaseHTTPRequestHandler):
        def do_GET(self):
            code = 200 if self.path == HEALTH_LIVE else 503
            try:
                self.send_response(code)
                self.send_header("Content-Length", "2")
                self.end_headers()
                self.wfile.write(b"{}")
            except OSError:  # the probe hangs up once it has the status line
                pass

        def log_message(self, *a):
            pass

    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), H)
    port = srv.server_address[1]
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    script = str(DEPLOY / "healthcheck.sh")
    env = dict(os.environ, DRSC_LISTEN=f"0.0.0.0:{port}")
    try:
        expect(subprocess.run([script], env=env, timeout=10).returncode == 0, "live: not 0")
        expect(subprocess.run([script, HEALTH_READY], env=env, timeout=10).returncode == 1, "503: not 1")
    finally:
        srv.shutdown()
        srv.server_close()
    with socket.socket() as s:  # a port with nothing listening
        s.bind(("127.0.0.1", 0))
        free = s.getsockname()[1]
    env["DRSC_LISTEN"] = f"0.0.0.0:{free}"
    p = subprocess.run([script], env=env, timeout=10, capture_output=True)
    expect(p.returncode == 1, "closed port: not 1")


# ---------------------------------------------------------------------------------------------
# The set-up scripts the Dockerfiles run
# ---------------------------------------------------------------------------------------------

@check("set-up scripts parse (bash -n); the CPU one has run (make test's `setup`)")
def _():
    for s in ("scripts/setup-libtorch.sh", "scripts/setup-libtorch-cuda.sh", "deploy/healthcheck.sh", "deploy/check/run.sh"):
        run("bash", "-n", str(ROOT / s))
    expect((ROOT / ".libtorch/.complete").exists(), ".libtorch not installed")


@check("setup-libtorch-cuda.sh --dry-run: torch==2.13.0 and its nvidia-* wheels resolve on PyPI (metadata only)")
def _():
    if OFFLINE:
        return "skipped: DRSC_DEPLOY_CHECK_OFFLINE=1"
    # Metadata only: the script's temporary files are watched, and a wheel download (torch's is
    # ~900 MB; pip's lazy wheels are sparse files, so blocks are counted, not sizes) stops it here
    # instead of filling the disk.
    p = run_disk_bounded(["bash", str(ROOT / "scripts/setup-libtorch-cuda.sh"), "--dry-run"], limit_mb=200)
    pins = re.findall(r"^\s+(\S+)==(\S+)$", p.stderr, re.M)
    names = {n for n, _ in pins}
    expect(("torch", "2.13.0") in pins, f"torch pin missing: {p.stderr}")
    for n in ("nvidia-cuda-runtime", "nvidia-cublas", "nvidia-cudnn-cu13", "nvidia-nccl-cu13"):
        expect(n in names, f"{n} missing")
    expect(not any(n in ("triton", "sympy") for n in names), "Python-only packages would be fetched")
    return f"{len(pins)} wheels"


# ---------------------------------------------------------------------------------------------
# Compose, Prometheus, Grafana
# ---------------------------------------------------------------------------------------------

def compose_config(*files) -> dict:
    args = [TOOLS["DOCKER_COMPOSE"]]
    for f in files:
        args += ["-f", str(DEPLOY / f)]
    return json.loads(run(*args, "config", "--format", "json", cwd=DEPLOY).stdout)


@check("docker compose config: deploy/compose.yaml (and + compose.gpu.yaml) is a valid Compose file")
def _():
    cpu = compose_config("compose.yaml")
    gpu = compose_config("compose.yaml", "compose.gpu.yaml")
    expect(set(cpu["services"]) == {"drsc", "prometheus", "grafana"}, "services")
    for cfg, device in ((cpu, "cpu"), (gpu, "cuda")):
        d = cfg["services"]["drsc"]
        env = d["environment"]
        expect(env["DRSC_LISTEN"] == f"0.0.0.0:{PORT}" and env["DRSC_DEVICE"] == device, "drsc env")
        expect(set(env) <= CONTRACT_ENV, f"unknown variables {set(env) - CONTRACT_ENV}")
        expect(d["healthcheck"]["test"][-1] == "/usr/local/bin/drsc-healthcheck", "healthcheck")
        grace = parse_duration(d["stop_grace_period"])
        expect(grace >= int(env["DRSC_DRAIN_TIMEOUT"]) + 5, "stop_grace_period < drain timeout + 5 s")
        for p in d["ports"]:
            expect(p["target"] == PORT and p.get("host_ip") == "127.0.0.1", f"port {p}")
    expect(gpu["services"]["drsc"]["build"]["dockerfile"] == "deploy/Dockerfile.cuda", "gpu dockerfile")
    dev = gpu["services"]["drsc"]["deploy"]["resources"]["reservations"]["devices"][0]
    expect(dev["driver"] == "nvidia" and "gpu" in dev["capabilities"], "gpu device reservation")
    for svc in cpu["services"].values():
        for v in svc.get("volumes", []):
            if v["type"] == "bind":
                expect(Path(v["source"]).exists(), f"bind mount source {v['source']} missing")
    b = cpu["services"]["drsc"]["build"]
    expect(Path(b["context"]).resolve() == ROOT and (ROOT / b["dockerfile"]).exists(), "build context")


@check("docker compose config rejects an invalid file (the validator really validates)")
def _():
    with tempfile.TemporaryDirectory() as d:
        bad = Path(d) / "compose.yaml"
        bad.write_text("services:\n  drsc:\n    image: drsc:cpu\n    healthcheck:\n      tset: [CMD, x]\n")
        p = run(TOOLS["DOCKER_COMPOSE"], "-f", str(bad), "config", "-q", check_rc=False)
        expect(p.returncode != 0, "accepted a misspelled key")


def prometheus_config() -> dict:
    return yaml.safe_load((DEPLOY / "prometheus/prometheus.yml").read_text())


@check("promtool check config: deploy/prometheus/prometheus.yml scrapes drsc:8080/metrics")
def _():
    cfg = prometheus_config()
    job = next(j for j in cfg["scrape_configs"] if j["job_name"] == "drsc")
    expect(job.get("metrics_path", "/metrics") == "/metrics", "metrics_path")
    sd = job["dns_sd_configs"][0]
    expect(sd["names"] == ["drsc"] and sd["port"] == PORT, "drsc target")
    compose = yaml.safe_load((DEPLOY / "compose.yaml").read_text())
    mount = next(v for v in compose["services"]["prometheus"]["volumes"] if v.startswith("./prometheus:"))
    inside = mount.split(":")[1]
    with tempfile.TemporaryDirectory() as d:
        # The rule file path is the one inside the container: point it at the repository's copy.
        for f in (DEPLOY / "prometheus").iterdir():
            shutil.copy(f, d)
        cfg["rule_files"] = [str(Path(d) / Path(r).relative_to(inside)) for r in cfg["rule_files"]]
        (Path(d) / "prometheus.yml").write_text(yaml.safe_dump(cfg))
        run(TOOLS["PROMTOOL"], "check", "config", str(Path(d) / "prometheus.yml"))


@check("promtool test rules: recording and alerting rules on contract-shaped series")
def _():
    run(TOOLS["PROMTOOL"], "check", "rules", str(DEPLOY / "prometheus/drsc.rules.yml"))
    run(TOOLS["PROMTOOL"], "test", "rules", str(DEPLOY / "check/prometheus-rules.test.yml"))
    rules = yaml.safe_load((DEPLOY / "prometheus/drsc.rules.yml").read_text())
    for g in rules["groups"]:
        for r in g["rules"]:
            unknown = metric_names(r["expr"]) - SERIES
            expect(not unknown, f"{r.get('record') or r.get('alert')}: unknown metrics {unknown}")


def grafana_dashboard() -> dict:
    return json.loads((DEPLOY / "grafana/dashboards/drsc.json").read_text())


def grafana_exprs(dash: dict) -> dict[str, str]:
    out = {}
    for p in dash["panels"]:
        for t in p.get("targets", []):
            e = t["expr"]
            for var, val in (("$__rate_interval", "1m"), ("$__range", "1h"), ("$instance", ".*"), ("$route", ".*")):
                e = e.replace(var, val)
            expect("$" not in e, f"panel {p['title']!r}: unknown variable in {t['expr']}")
            out[f"panel{p['id']}_{t['refId']}"] = e
    return out


@check("Grafana dashboard: valid JSON, every query parses (promtool), uses only contract metrics, "
       "covers queue depth, latency p50/p95/p99, batch size, GS frames/s, worker restarts")
def _():
    dash = grafana_dashboard()
    ids = [p["id"] for p in dash["panels"]]
    expect(len(ids) == len(set(ids)), "duplicate panel ids")
    expect({v["name"] for v in dash["templating"]["list"]} >= {"datasource", "instance", "route"}, "variables")
    for p in dash["panels"]:
        expect(p["datasource"]["uid"] == "${datasource}", f"{p['title']}: fixed data source")
        g = p["gridPos"]
        expect(0 <= g["x"] and g["x"] + g["w"] <= 24, f"{p['title']}: gridPos")
    exprs = grafana_exprs(dash)
    promql_ok(exprs)
    used = set().union(*map(metric_names, exprs.values()))
    expect(used <= SERIES, f"unknown metrics {used - SERIES}")
    bases = {re.sub(r"_(bucket|sum|count)$", "", m) for m in used}
    expect(bases >= COUNTERS | GAUGES | HISTOGRAMS, f"not on the dashboard: {(COUNTERS | GAUGES | HISTOGRAMS) - bases}")
    alltext = " ".join(exprs.values())
    for q in ("0.50", "0.95", "0.99"):
        expect(f"histogram_quantile({q}, sum by (le) (rate(drsc_http_request_duration_seconds_bucket" in alltext, q)
    return f"{len(dash['panels'])} panels, {len(exprs)} queries"


@check("Grafana provisioning: data source is compose's prometheus:9090, dashboards path is the mounted one")
def _():
    ds = yaml.safe_load((DEPLOY / "grafana/provisioning/datasources/prometheus.yaml").read_text())
    expect(ds["datasources"][0]["url"] == "http://prometheus:9090", "data source url")
    prov = yaml.safe_load((DEPLOY / "grafana/provisioning/dashboards/drsc.yaml").read_text())
    path = prov["providers"][0]["options"]["path"]
    compose = yaml.safe_load((DEPLOY / "compose.yaml").read_text())
    mounts = {v.split(":")[1]: v.split(":")[0] for v in compose["services"]["grafana"]["volumes"]}
    expect(mounts.get(path) == "./grafana/dashboards", f"{path} is not where the dashboards are mounted")
    home = compose["services"]["grafana"]["environment"]["GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH"]
    expect((DEPLOY / "grafana/dashboards" / Path(home).relative_to(path)).exists(), "home dashboard")


# ---------------------------------------------------------------------------------------------
# Kubernetes
# ---------------------------------------------------------------------------------------------

def kustomizations() -> list[Path]:
    return sorted(K8S.rglob("kustomization.yaml"))


@check("every kustomization's resources, components and patches exist")
def _():
    n = 0
    for k in kustomizations():
        doc = yaml.safe_load(k.read_text())
        refs = list(doc.get("resources", [])) + list(doc.get("components", []))
        refs += [p["path"] for p in doc.get("patches", []) if "path" in p]
        refs += [e for g in doc.get("configMapGenerator", []) for e in g.get("envs", []) + g.get("files", [])]
        for r in refs:
            expect((k.parent / r).exists(), f"{k.relative_to(ROOT)}: {r} missing")
            n += 1
    return f"{n} references"


def render(overlay: str) -> list[dict]:
    out = run(TOOLS["KUBECTL"], "kustomize", str(K8S / "overlays" / overlay)).stdout
    return [d for d in yaml.safe_load_all(out) if d]


def schema_validate(docs: list[dict], where: str) -> None:
    for v in K8S_VERSIONS:
        for d in docs:
            try:
                kubernetes_validate.validate(d, v, strict=True)
            except kubernetes_validate.ValidationError as e:
                path = ".".join(map(str, e.path))
                raise AssertionError(f"{where} {d['kind']}/{d['metadata']['name']} @ {v}: {path}: {e.message}")


def by_kind(docs: list[dict]) -> dict[str, dict]:
    kinds = {}
    for d in docs:
        expect(d["kind"] not in kinds, f"two {d['kind']} objects")
        kinds[d["kind"]] = d
    return kinds


def adapter_rule() -> dict:
    values = yaml.safe_load((K8S / "prometheus-adapter/values.yaml").read_text())
    expect(values["rules"]["default"] is False, "adapter default rules on")
    (rule,) = values["rules"]["custom"]
    return rule


for _overlay in ("cpu", "gpu"):

    @check(f"kustomize build overlays/{_overlay}: renders, valid against the Kubernetes "
           f"{' and '.join(v[:-2] for v in K8S_VERSIONS)} schemas (strict)")
    def _(overlay=_overlay):
        docs = render(overlay)
        schema_validate(docs, f"overlays/{overlay}")
        expect(sorted(d["kind"] for d in docs) == sorted(
            ["Namespace", "ConfigMap", "Service", "Deployment", "PodDisruptionBudget", "HorizontalPodAutoscaler"]),
            "kinds")
        return f"{len(docs)} objects"

    @check(f"overlays/{_overlay}: probes, drain/grace period, config, selectors, HPA and device wiring")
    def _(overlay=_overlay):
        k = by_kind(render(overlay))
        dep, svc, pdb, hpa, cm = (k[x] for x in ("Deployment", "Service", "PodDisruptionBudget",
                                                 "HorizontalPodAutoscaler", "ConfigMap"))
        pod = dep["spec"]["template"]
        labels = pod["metadata"]["labels"]
        (c,) = pod["spec"]["containers"]
        # Probes on the KServe-style health endpoints, on the named port 8080.
        expect(c["ports"] == [{"name": "http", "containerPort": PORT, "protocol": "TCP"}], "ports")
        for probe, path in (("startupProbe", HEALTH_LIVE), ("livenessProbe", HEALTH_LIVE), ("readinessProbe", HEALTH_READY)):
            expect(c[probe]["httpGet"] == {"path": path, "port": "http"}, f"{probe}")
        # Configuration: the generated ConfigMap, contract variables only.
        expect(c["envFrom"] == [{"configMapRef": {"name": cm["metadata"]["name"]}}], "envFrom")
        env = cm["data"]
        expect(set(env) <= CONTRACT_ENV, f"unknown variables {set(env) - CONTRACT_ENV}")
        expect(env["DRSC_LISTEN"] == f"0.0.0.0:{PORT}", "DRSC_LISTEN")
        # Access control: the key file comes from the Secret, mounted read-only where
        # DRSC_API_KEYS_FILE points.
        keys = env.get("DRSC_API_KEYS_FILE", "")
        vols = {v["name"]: v for v in pod["spec"]["volumes"]}
        mounts = [m for m in c["volumeMounts"] if vols.get(m["name"], {}).get("secret", {}).get("secretName") == "drsc-api-keys"]
        expect(len(mounts) == 1 and mounts[0].get("readOnly") and keys.startswith(mounts[0]["mountPath"].rstrip("/") + "/"),
               f"DRSC_API_KEYS_FILE {keys!r} is not in the read-only mount of the Secret drsc-api-keys")
        # Graceful termination: preStop sleep + drain timeout + margin within the grace period.
        pre = c["lifecycle"]["preStop"]["exec"]["command"]
        expect(pre[0] == "sleep", "preStop")
        grace = pod["spec"]["terminationGracePeriodSeconds"]
        expect(grace >= int(pre[1]) + int(env["DRSC_DRAIN_TIMEOUT"]) + 5,
               f"terminationGracePeriodSeconds {grace} < preStop {pre[1]} + drain {env['DRSC_DRAIN_TIMEOUT']} + 5")
        # The image's user, read-only root with /tmp writable.
        sc = pod["spec"]["securityContext"]
        expect(sc["runAsNonRoot"] and sc["runAsUser"] == RUNTIME_UID, "runAsUser")
        expect(c["securityContext"]["readOnlyRootFilesystem"] and any(m["mountPath"] == "/tmp" for m in c["volumeMounts"]), "/tmp")
        # Threads: workers x threads within the CPU limit.
        lim = c["resources"]["limits"]
        expect(int(env["DRSC_WORKERS"]) * int(env["DRSC_THREADS"]) <= float(lim["cpu"]), "workers x threads > cpu limit")
        # Selectors all pick exactly the pods.
        expect(dep["spec"]["selector"]["matchLabels"] == labels, "Deployment selector")
        expect(svc["spec"]["selector"] == labels, "Service selector")
        expect(pdb["spec"]["selector"]["matchLabels"] == labels, "PDB selector")
        expect(svc["spec"]["ports"][0]["targetPort"] == "http" and svc["spec"]["ports"][0]["port"] == PORT, "Service port")
        ann = pod["metadata"]["annotations"]
        expect(ann["prometheus.io/port"] == str(PORT) and ann["prometheus.io/path"] == "/metrics", "scrape annotations")
        # HPA: this Deployment, CPU and the adapter's queue-wait metric.
        expect(hpa["spec"]["scaleTargetRef"] == {"apiVersion": "apps/v1", "kind": "Deployment", "name": dep["metadata"]["name"]}, "scaleTargetRef")
        expect("replicas" not in dep["spec"], "Deployment sets replicas: kubectl apply would fight the HPA")
        metrics = {m["type"]: m for m in hpa["spec"]["metrics"]}
        expect(metrics["Resource"]["resource"]["name"] == "cpu", "cpu metric")
        expect(metrics["Pods"]["pods"]["metric"]["name"] == adapter_rule()["name"]["as"], "HPA metric != adapter rule name")
        expect(hpa["spec"]["minReplicas"] >= 2, "minReplicas < 2: the PDB would allow a full outage")
        # Device.
        image = c["image"]
        if overlay == "gpu":
            expect(lim.get("nvidia.com/gpu") == 1 and env["DRSC_DEVICE"] == "cuda", "GPU limit / DRSC_DEVICE")
            expect(image.endswith(":cuda"), f"image {image}")
            expect(any(t["key"] == "nvidia.com/gpu" for t in pod["spec"]["tolerations"]), "toleration")
            expect(pod["spec"]["nodeSelector"], "nodeSelector")
        else:
            expect("nvidia.com/gpu" not in lim and env["DRSC_DEVICE"] == "cpu", "CPU overlay asks for a GPU")
            expect(image.endswith(":cpu"), f"image {image}")
        return f"grace {grace}s >= {pre[1]} + {env['DRSC_DRAIN_TIMEOUT']} + 5"


@check("components/external-model on top of overlays/cpu: valid, mounts /models read-only, DRSC_MODEL there")
def _():
    with tempfile.TemporaryDirectory(dir=K8S) as d:
        # A throw-away overlay (inside deploy/k8s: kustomize only loads files below its root).
        rel = os.path.relpath(K8S, d)
        (Path(d) / "kustomization.yaml").write_text(yaml.safe_dump({
            "apiVersion": "kustomize.config.k8s.io/v1beta1", "kind": "Kustomization",
            "resources": [f"{rel}/overlays/cpu"], "components": [f"{rel}/components/external-model"]}))
        out = run(TOOLS["KUBECTL"], "kustomize", d).stdout
    docs = [x for x in yaml.safe_load_all(out) if x]
    schema_validate(docs, "cpu + external-model")
    k = by_kind(docs)
    pod = k["Deployment"]["spec"]["template"]["spec"]
    (c,) = pod["containers"]
    model = k["ConfigMap"]["data"]["DRSC_MODEL"]
    mounts = {m["name"]: m for m in c["volumeMounts"]}
    expect(mounts["models"]["readOnly"] and model.startswith(mounts["models"]["mountPath"] + "/"), "mount")
    expect(mounts["tmp"]["mountPath"] == "/tmp", "the base's /tmp mount was lost in the merge")
    vols = {v["name"]: v for v in pod["volumes"]}
    expect(vols["models"]["persistentVolumeClaim"]["claimName"] == "drsc-models", "claim")
    expect(k["ConfigMap"]["data"]["DRSC_DEVICE"] == "cpu", "merge lost the base config")
    return model


@check("kubernetes-validate rejects an invalid Deployment (the schemas really apply)")
def _():
    dep = by_kind(render("cpu"))["Deployment"]
    dep["spec"]["template"]["spec"]["containers"][0]["livenesProbe"] = {}
    try:
        kubernetes_validate.validate(dep, K8S_VERSIONS[-1], strict=True)
    except kubernetes_validate.ValidationError:
        return
    raise AssertionError("a misspelled field passed")


@check("examples/: Ingress valid against the schemas; PodMonitor selects the pods' http port")
def _():
    ing = [d for d in yaml.safe_load_all((K8S / "examples/ingress-nginx.yaml").read_text()) if d]
    schema_validate(ing, "examples/ingress-nginx.yaml")
    k = by_kind(render("cpu"))
    backend = ing[0]["spec"]["rules"][0]["http"]["paths"][0]["backend"]["service"]
    expect(backend == {"name": k["Service"]["metadata"]["name"], "port": {"name": "http"}}, "Ingress backend")
    pm = yaml.safe_load((K8S / "examples/podmonitor.yaml").read_text())
    expect(pm["apiVersion"] == "monitoring.coreos.com/v1" and pm["kind"] == "PodMonitor", "PodMonitor kind")
    labels = k["Deployment"]["spec"]["template"]["metadata"]["labels"]
    expect(all(labels.get(a) == b for a, b in pm["spec"]["selector"]["matchLabels"].items()), "PodMonitor selector")
    ep = pm["spec"]["podMetricsEndpoints"][0]
    expect(ep["port"] == "http" and ep["path"] == "/metrics", "PodMonitor endpoint")


@check("Prometheus Adapter rule: PromQL parses, per-pod mean queue wait is right and 0 (not NaN) when idle")
def _():
    rule = adapter_rule()
    expect(metric_names(rule["seriesQuery"] + rule["metricsQuery"]) <= SERIES, "unknown metrics")
    q = (rule["metricsQuery"].replace("<<.LabelMatchers>>", 'namespace="drsc",pod=~"drsc-.*"')
         .replace("<<.GroupBy>>", "namespace, pod").replace("<<.Series>>", "drsc_queue_wait_seconds_count"))
    expect("<<" not in q, f"unknown template in {rule['metricsQuery']}")
    promql_ok({"adapter": q})
    series = []
    for pod, waited, n in (("drsc-a", 3.0, 15), ("drsc-b", 0, 0)):  # per 15 s
        lab = f'namespace="drsc", pod="{pod}"'
        series += [{"series": f"drsc_queue_wait_seconds_sum{{{lab}}}", "values": f"0+{waited}x20"},
                   {"series": f"drsc_queue_wait_seconds_count{{{lab}}}", "values": f"0+{n}x20"}]
    with tempfile.TemporaryDirectory() as d:
        (Path(d) / "rules.yml").write_text(yaml.safe_dump({"groups": [{"name": "a", "rules": [{"record": "adapter:value", "expr": q}]}]}))
        (Path(d) / "test.yml").write_text(yaml.safe_dump({
            "rule_files": ["rules.yml"], "evaluation_interval": "15s",
            "tests": [{"interval": "15s", "input_series": series, "promql_expr_test": [{
                "expr": "round(adapter:value, 0.000001)", "eval_time": "3m",
                "exp_samples": [{"labels": '{namespace="drsc", pod="drsc-a"}', "value": 0.2},
                                {"labels": '{namespace="drsc", pod="drsc-b"}', "value": 0}]}]}]}))
        run(TOOLS["PROMTOOL"], "test", "rules", str(Path(d) / "test.yml"))
    series_metric = re.match(r"\s*([a-z_]+)", rule["seriesQuery"]).group(1)
    expect(re.fullmatch(rule["name"]["matches"].strip("^$"), series_metric), "name.matches does not match seriesQuery")


def main() -> int:
    failed = [n for n, ok in results if not ok]
    print(f"deploy-check: {len(results) - len(failed)} passed, {len(failed)} failed")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
