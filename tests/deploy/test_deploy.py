#!/usr/bin/python3
"""The operator-facing deploy/ files, checked against the real components (ctest: deploy_tests).

Live (one vla-server and one Prometheus for the whole run):
  * deploy/docker/stage.sh stages the container image's files out of this build; the staged
    vla-server is started with the Dockerfile's own ENTRYPOINT flags (paths under the staging
    dir, loopback ports appended: the last of a repeated flag wins), and the Dockerfile's
    HEALTHCHECK command (the staged vla-health-probe) must report SERVING.
  * Debian's prometheus runs deploy/prometheus/prometheus.yml (its target replaced by the
    server's metrics port, a 1 s interval, the real alerts.yml) and must scrape the step-latency
    and reuse series with the values the server itself reports after a few real episodes.
  * `promtool check metrics` on the live /metrics; every Grafana panel's PromQL only names
    metrics the live /metrics exports, and each one, run by Prometheus, returns finite data.
Static: `promtool check config|rules`, `promtool test rules` (tests/deploy/alerts_test.yml), the
Dockerfile's RUN steps call the CI scripts, and the compose file, the Grafana provisioning and the
Kubernetes manifests agree with each other, with the image and with the server's flags.

Environment: VLA_SOURCE_DIR, VLA_BINARY_DIR (set by ctest). Needs promtool and prometheus
(deploy/install-deps.sh). Every wait is bounded; the whole run takes ~20-40 s.
"""

import copy
import functools
import json
import math
import os
import re
import shutil
import socket
import subprocess
import tempfile
import time
import unittest
import urllib.parse
import urllib.request

import yaml

SRC = os.environ.get("VLA_SOURCE_DIR", os.path.join(os.path.dirname(__file__), "..", ".."))
BUILD = os.environ.get("VLA_BINARY_DIR", os.path.join(SRC, "build"))
DEPLOY = os.path.join(SRC, "deploy")
IMAGE_ROOT = "/opt/vla/"  # where the Dockerfile's runtime stage keeps what stage.sh staged
INSTRUCTION = "pick up the black bowl and place it on the plate"


def read(path):
    with open(path, encoding="utf-8") as f:
        return f.read()


def run(args, timeout=60, **kw):
    return subprocess.run(args, capture_output=True, text=True, timeout=timeout, **kw)


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def http_get(url, timeout=10):
    with urllib.request.urlopen(url, timeout=timeout) as r:
        return r.read().decode("utf-8")


# --- PromQL: the metric names an expression selects ------------------------------------------
_LABEL_LISTS = re.compile(r"\b(by|without|on|ignoring|group_left|group_right)\s*\([^)]*\)")
_KEYWORDS = {"and", "or", "unless", "bool", "offset", "inf", "nan", "by", "without", "on",
             "ignoring", "group_left", "group_right"}


def metric_names(expr):
    """Metric names selected by a PromQL expression (or a Grafana label_values(...) query)."""
    m = re.fullmatch(r"\s*label_values\(\s*([a-zA-Z_:][a-zA-Z0-9_:]*)\s*,.*\)\s*", expr)
    if m:
        return {m.group(1)}
    e = re.sub(r'"(?:[^"\\]|\\.)*"', '""', expr)  # string literals (label values)
    e = re.sub(r"\{[^}]*\}", " ", e)  # label matchers
    e = re.sub(r"\[[^\]]*\]", " ", e)  # range and subquery durations
    e = _LABEL_LISTS.sub(" ", e)  # grouping label lists
    names = set()
    for tok in re.finditer(r"[a-zA-Z_:][a-zA-Z0-9_:]*", e):
        before = e[tok.start() - 1] if tok.start() else " "
        if before.isdigit() or before in ".$":  # 1e9, 5m, $variables
            continue
        if e[tok.end():].lstrip().startswith("("):  # a function or an aggregation
            continue
        if tok.group(0).lower() in _KEYWORDS:
            continue
        names.add(tok.group(0))
    return names


def exported_names(metrics_text):
    """Series names in a /metrics exposition: each sample's, and each histogram's (summary's)
    _bucket, _sum and _count — never the bare family name of those, which selects nothing."""
    names = set()
    for line in metrics_text.splitlines():
        if line.startswith("# TYPE "):
            _, _, name, kind = line.split()[:4]
            if kind == "histogram":
                names |= {name + "_bucket", name + "_sum", name + "_count"}
            elif kind == "summary":
                names |= {name + "_sum", name + "_count"}
            else:
                names.add(name)
        elif line and not line.startswith("#"):
            names.add(re.match(r"[a-zA-Z_:][a-zA-Z0-9_:]*", line).group(0))
    return names


def dashboard_queries(dashboard):
    """(panel title, expression) of every PromQL query in a Grafana dashboard JSON."""
    out = []

    def walk(panels):
        for p in panels:
            for t in p.get("targets", []):
                if t.get("expr"):
                    out.append((p["title"], t["expr"]))
            walk(p.get("panels", []))

    walk(dashboard["panels"])
    for v in dashboard.get("templating", {}).get("list", []):
        if v.get("type") == "query":
            q = v["query"]["query"] if isinstance(v["query"], dict) else v["query"]
            out.append(("variable " + v["name"], q))
    return out


def alert_expressions(rules_path):
    doc = yaml.safe_load(read(rules_path))
    return [(r.get("alert") or r.get("record"), r["expr"]) for g in doc["groups"] for r in g["rules"]]


# --- Dockerfile ------------------------------------------------------------------------------
def dockerfile_stages(text):
    """[(stage name, [(INSTRUCTION, arguments)])] with continuation lines joined."""
    instructions, cur = [], ""
    for raw in text.splitlines():
        line = raw.strip()
        if line.startswith("#") or (not line and not cur):
            continue
        if line.endswith("\\"):
            cur += line[:-1] + " "
            continue
        cur += line
        word, _, rest = cur.partition(" ")
        instructions.append((word.upper(), rest.strip()))
        cur = ""
    stages = []
    for word, rest in instructions:
        if word == "FROM":
            m = re.search(r"\bAS\s+(\S+)", rest, re.I)
            stages.append((m.group(1) if m else str(len(stages)), []))
        elif stages:
            stages[-1][1].append((word, rest))
    return stages


def exec_form(rest):
    """The argv of an exec-form (JSON array) ENTRYPOINT / CMD / HEALTHCHECK ... CMD."""
    return json.loads(rest[rest.index("["):])


def flag_value(argv, name):
    """The value of --name=V in argv (the last one wins, as in absl)."""
    values = [a.split("=", 1)[1] for a in argv if a.startswith("--" + name + "=")]
    return values[-1] if values else None


@functools.lru_cache(maxsize=None)
def server_flags():
    """Flag names vla-server defines (from --helpfull)."""
    r = run([os.path.join(BUILD, "bin", "vla-server"), "--helpfull"], timeout=30)
    return set(re.findall(r"^\s+--([a-z0-9_]+)\b", r.stdout + r.stderr, re.M))


def flags_in(args):
    return {a[2:].split("=", 1)[0] for a in args if a.startswith("--")}


DOCKERFILE = dockerfile_stages(read(os.path.join(SRC, "Dockerfile")))


def stage(name):
    for n, ins in DOCKERFILE:
        if n == name:
            return ins
    raise AssertionError(f"Dockerfile has no stage {name}")


def instruction(stage_name, word):
    return [rest for w, rest in stage(stage_name) if w == word]


ENTRYPOINT = exec_form(instruction("runtime", "ENTRYPOINT")[-1])
HEALTHCHECK = exec_form(instruction("runtime", "HEALTHCHECK")[-1])
GRPC_PORT = int(flag_value(ENTRYPOINT, "listen").rsplit(":", 1)[1])
METRICS_PORT = int(flag_value(ENTRYPOINT, "metrics_listen").rsplit(":", 1)[1])


class PromQLNamesTest(unittest.TestCase):
    """The name extraction the dashboard and alert checks rely on."""

    def test_finds_histogram_series_and_skips_functions_labels_and_keywords(self):
        self.assertEqual(
            metric_names('histogram_quantile(0.99, sum by (le, stage) '
                         '(rate(vla_step_duration_seconds_bucket{instance=~"$instance", '
                         'stage="total"}[$__rate_interval])))'),
            {"vla_step_duration_seconds_bucket"})
        self.assertEqual(
            metric_names('1 - sum(rate(a_total[5m])) / ignoring (code) group_left '
                         'sum by (instance) (rate(b_total{code!="OK"}[1m] offset 5m)) > 1e9'),
            {"a_total", "b_total"})
        self.assertEqual(metric_names("label_values(vla_model_info, instance)"),
                         {"vla_model_info"})
        self.assertEqual(metric_names("up == 0"), {"up"})


class StaticConfigTest(unittest.TestCase):
    """promtool on the configuration; the files agreeing with each other and with the server."""

    def promtool(self, *args):
        r = run(["promtool", *args], timeout=60, cwd=SRC)
        self.assertEqual(r.returncode, 0, f"promtool {' '.join(args)}:\n{r.stdout}{r.stderr}")
        return r.stdout

    def test_promtool_check_config(self):
        out = self.promtool("check", "config", "deploy/prometheus/prometheus.yml")
        self.assertIn("1 rule files found", out)

    def test_promtool_check_rules(self):
        self.assertIn("SUCCESS", self.promtool("check", "rules", "deploy/prometheus/alerts.yml"))

    def test_promtool_test_rules(self):
        self.assertIn("SUCCESS", self.promtool("test", "rules", "tests/deploy/alerts_test.yml"))

    def test_every_alert_has_a_unit_test(self):
        tested = set(re.findall(r"alertname:\s*(\S+)",
                                read(os.path.join(SRC, "tests/deploy/alerts_test.yml"))))
        alerts = {name for name, _ in alert_expressions(os.path.join(DEPLOY, "prometheus/alerts.yml"))}
        self.assertEqual(alerts - tested, set())

    def test_dockerfile_builds_with_the_ci_scripts(self):
        runs = " ".join(instruction("build", "RUN"))
        for script in ("deploy/install-deps.sh", "deploy/build.sh", "deploy/docker/stage.sh"):
            self.assertIn(script, runs)
        # deploy/test.sh (CI) builds through the same script
        self.assertRegex(read(os.path.join(DEPLOY, "test.sh")), r"(?m)^[^#]*deploy/build\.sh")
        for script in set(re.findall(r"deploy/[\w/.-]+\.sh", runs)):
            self.assertTrue(os.access(os.path.join(SRC, script), os.X_OK), script)
        for w, rest in stage("build"):
            if w == "COPY":
                for src in rest.split()[:-1]:
                    self.assertTrue(os.path.exists(os.path.join(SRC, src)), f"COPY {src}")
        self.assertTrue(any("VLA_CUDA" in a for a in instruction("build", "ARG")),
                        "the CPU-only variant is the build arg VLA_CUDA=OFF")

    def test_dockerfile_runtime_stage(self):
        self.assertEqual([w for w, _ in stage("runtime") if w == "COPY"], ["COPY"])
        self.assertTrue(instruction("runtime", "COPY")[0].startswith("--from=build "))
        user = instruction("runtime", "USER")[-1].split(":")[0]
        self.assertNotIn(user, ("root", "0"))
        self.assertRegex(" ".join(instruction("runtime", "RUN")), rf"useradd .*\b{user}\b")
        self.assertIn("/models", instruction("runtime", "VOLUME")[-1])
        exposed = {int(p) for e in instruction("runtime", "EXPOSE") for p in e.split()}
        self.assertEqual(exposed, {GRPC_PORT, METRICS_PORT})
        self.assertEqual(flag_value(HEALTHCHECK, "server"), f"127.0.0.1:{GRPC_PORT}")
        self.assertEqual(flag_value(ENTRYPOINT, "model"), IMAGE_ROOT + "models/openvla-tiny")
        self.assertEqual(flags_in(ENTRYPOINT) - server_flags(), set())

    def test_compose_wires_server_prometheus_and_grafana(self):
        cdir = os.path.join(DEPLOY, "compose")
        compose = yaml.safe_load(read(os.path.join(cdir, "compose.yaml")))
        services = compose["services"]
        self.assertEqual(set(services), {"vla-server", "prometheus", "grafana"})
        server = services["vla-server"]
        self.assertTrue(os.path.isfile(os.path.join(cdir, server["build"]["context"], "Dockerfile")))
        self.assertEqual(flags_in(server["command"]) - server_flags(), set())
        self.assertIn(f"{GRPC_PORT}:{GRPC_PORT}", server["ports"])
        self.assertIn(f"{METRICS_PORT}:{METRICS_PORT}", server["ports"])
        gpus = server["deploy"]["resources"]["reservations"]["devices"]
        self.assertEqual((gpus[0]["driver"], gpus[0]["count"]), ("nvidia", 1))
        self.assertTrue(any(v.endswith(":/models:ro") for v in server["volumes"]))

        def mounts(svc):  # container path -> host path, resolved against the compose folder
            out = {}
            for v in services[svc]["volumes"]:
                host, target = v.split(":")[:2]
                if host.startswith("."):
                    out[target] = os.path.normpath(os.path.join(cdir, host))
            return out

        prom = mounts("prometheus")["/etc/prometheus"]
        self.assertEqual(prom, os.path.join(DEPLOY, "prometheus"))
        self.assertIn("--config.file=/etc/prometheus/prometheus.yml",
                      services["prometheus"]["command"])
        scrape = yaml.safe_load(read(os.path.join(prom, "prometheus.yml")))
        job = next(j for j in scrape["scrape_configs"] if j["job_name"] == "vla-server")
        self.assertEqual(job["static_configs"][0]["targets"], [f"vla-server:{METRICS_PORT}"])

        graf = mounts("grafana")
        prov = graf["/etc/grafana/provisioning"]
        ds = yaml.safe_load(read(os.path.join(prov, "datasources", "prometheus.yml")))["datasources"][0]
        self.assertEqual((ds["type"], ds["url"]), ("prometheus", "http://prometheus:9090"))
        # Prometheus' default port, which the data source's URL names
        self.assertFalse([a for a in services["prometheus"]["command"] if "listen-address" in a])
        self.assertIn("9090:9090", services["prometheus"]["ports"])
        provider = yaml.safe_load(read(os.path.join(prov, "dashboards", "vla.yml")))["providers"][0]
        dash_dir = graf[provider["options"]["path"]]
        self.assertTrue(os.path.isfile(os.path.join(dash_dir, "vla-server.json")))
        home = services["grafana"]["environment"]["GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH"]
        self.assertTrue(home.startswith(provider["options"]["path"] + "/"))
        self.assertTrue(os.path.isfile(os.path.join(dash_dir, os.path.basename(home))))

        class Loader(yaml.SafeLoader):
            pass

        Loader.add_constructor("!reset", lambda loader, node: "!reset")
        cpu = yaml.load(read(os.path.join(cdir, "compose.cpu.yaml")), Loader=Loader)
        self.assertEqual(cpu["services"]["vla-server"]["deploy"], "!reset")

    def test_kubernetes_manifests(self):
        base = os.path.join(DEPLOY, "k8s", "base")
        docs = {}
        for f in yaml.safe_load(read(os.path.join(base, "kustomization.yaml")))["resources"]:
            for d in yaml.safe_load_all(read(os.path.join(base, f))):
                docs[d["kind"]] = d
        dep, svc, cm = docs["Deployment"], docs["Service"], docs["ConfigMap"]
        pod = dep["spec"]["template"]
        self.assertEqual(dep["spec"]["selector"]["matchLabels"], pod["metadata"]["labels"])
        self.assertEqual(svc["spec"]["selector"], pod["metadata"]["labels"])
        (c,) = pod["spec"]["containers"]
        self.assertEqual(c["resources"]["limits"]["nvidia.com/gpu"], 1)
        ports = {p["name"]: p["containerPort"] for p in c["ports"]}
        self.assertEqual(ports, {"grpc": GRPC_PORT, "metrics": METRICS_PORT})
        for probe in ("startupProbe", "readinessProbe", "livenessProbe"):
            self.assertEqual(c[probe]["grpc"]["port"], GRPC_PORT, probe)
        self.assertEqual({p["targetPort"] for p in svc["spec"]["ports"]}, set(ports))
        ann = pod["metadata"]["annotations"]
        self.assertEqual(int(ann["prometheus.io/port"]), METRICS_PORT)
        self.assertEqual(flags_in(c["args"]) - server_flags(), set())
        used = set(re.findall(r"\$\(([A-Z0-9_]+)\)", " ".join(c["args"])))
        self.assertEqual(used, set(cm["data"]))
        self.assertEqual(c["envFrom"][0]["configMapRef"]["name"], cm["metadata"]["name"])
        self.assertEqual(cm["data"]["VLA_MODEL"], flag_value(ENTRYPOINT, "model"))
        runtime_runs = " ".join(instruction("runtime", "RUN"))
        uid = re.search(r"useradd [^&]*--uid (\d+)", runtime_runs)
        gid = re.search(r"groupadd [^&]*--gid (\d+)", runtime_runs)
        self.assertEqual(pod["spec"]["securityContext"]["runAsUser"], int(uid.group(1)))
        self.assertEqual(pod["spec"]["securityContext"]["runAsGroup"], int(gid.group(1)))
        kubectl = shutil.which("kubectl")
        if kubectl:  # not installed by deploy/install-deps.sh: rendered when present
            for overlay in ("base", "checkpoint", "tls"):
                r = run([kubectl, "kustomize", os.path.join(DEPLOY, "k8s", overlay)], timeout=60)
                self.assertEqual(r.returncode, 0, r.stderr)
                rendered = {d["kind"]: d for d in yaml.safe_load_all(r.stdout)}
                if overlay == "checkpoint":
                    spec = rendered["Deployment"]["spec"]["template"]["spec"]
                    self.assertEqual(spec["containers"][0]["volumeMounts"][0]["mountPath"], "/models")
                    self.assertTrue(rendered["ConfigMap"]["data"]["VLA_MODEL"].startswith("/models/"))


def start_server(argv, tmp, name):
    """Spawns a vla-server (logs and ready file under tmp); returns (process, ready addresses)."""
    ready, log = os.path.join(tmp, name + ".ready.json"), os.path.join(tmp, name + ".log")
    with open(log, "w") as f:
        proc = subprocess.Popen(argv + [f"--ready_file={ready}"], stdout=f, stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 60
    while not os.path.exists(ready):
        if proc.poll() is not None or time.monotonic() > deadline:
            stop(proc)
            raise AssertionError(f"vla-server exited or was not ready in 60 s:\n{read(log)}")
        time.sleep(0.05)
    return proc, json.loads(read(ready))


def stop(proc):
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)


class LiveMonitoringTest(unittest.TestCase):
    """The staged image's server, scraped by a real Prometheus running the deploy/ config."""

    procs = []

    @classmethod
    def setUpClass(cls):
        cls.tmp = tempfile.mkdtemp(prefix="vla-deploy-test-")
        try:
            cls._start()
        except BaseException:
            cls.tearDownClass()
            raise

    @classmethod
    def _start(cls):
        cls.root = os.path.join(cls.tmp, "image")
        # CI's CUDA toolkit (when the build found one) is not from apt; the image's is.
        env = dict(os.environ, VLA_STAGE_UNPACKAGED=r"^/usr/local/cuda")
        r = run([os.path.join(DEPLOY, "docker", "stage.sh"), BUILD, cls.root], timeout=120, env=env)
        assert r.returncode == 0, f"stage.sh failed:\n{r.stdout}{r.stderr}"

        cls.server, addrs = start_server(
            cls.staged(ENTRYPOINT) + ["--listen=127.0.0.1:0", "--metrics_listen=127.0.0.1:0",
                                      "--device=cpu"], cls.tmp, "server")
        cls.procs.append(cls.server)
        cls.grpc, cls.metrics = addrs["grpc"], addrs["metrics"]

        # Warm-up traffic before the first scrape, so that every series the dashboard shows
        # exists in both samples of a rate(): one step of each policy and one rejected Predict.
        cls.steps = {"infoentropy": 0, "none": 0}
        cls.errors = 0
        cls._traffic({"infoentropy": 1, "none": 1})

        config = yaml.safe_load(read(os.path.join(DEPLOY, "prometheus", "prometheus.yml")))
        config["global"].update(scrape_interval="1s", scrape_timeout="1s", evaluation_interval="1s")
        config["rule_files"] = [os.path.join(DEPLOY, "prometheus", r) for r in config["rule_files"]]
        (job,) = [j for j in config["scrape_configs"] if j["job_name"] == "vla-server"]
        job["static_configs"] = [{"targets": [cls.metrics]}]
        cfg = os.path.join(cls.tmp, "prometheus.yml")
        with open(cfg, "w") as f:
            yaml.safe_dump(config, f)
        for attempt in range(3):  # the free port may be taken between probe and bind
            port = free_port()
            cls.prom = f"http://127.0.0.1:{port}"
            cls.prom_log = os.path.join(cls.tmp, f"prometheus.{attempt}.log")
            cls.prometheus = cls._spawn(
                ["prometheus", f"--config.file={cfg}", f"--web.listen-address=127.0.0.1:{port}",
                 f"--storage.tsdb.path={os.path.join(cls.tmp, f'tsdb{attempt}')}"], cls.prom_log)
            if cls._wait(lambda: cls.prometheus.poll() is not None or cls._up(), 30):
                if cls.prometheus.poll() is None:
                    break
        assert cls.prometheus.poll() is None, "prometheus exited:\n" + read(cls.prom_log)
        # The warm-up counts scraped: the baseline of every rate().
        assert cls._wait(lambda: cls._scraped_steps() == 2, 20), "no scrape of the warm-up steps"

        cls._traffic({"infoentropy": 5, "none": 2})
        want = sum(cls.steps.values())
        assert cls._wait(lambda: cls._scraped_steps() == want, 20), "steps not scraped in 20 s"
        time.sleep(2.5)  # two more samples: rate() over the window sees the increase settled

    @classmethod
    def tearDownClass(cls):
        for p in cls.procs:
            stop(p)
        shutil.rmtree(cls.tmp, ignore_errors=True)

    @classmethod
    def staged(cls, argv):
        """argv with the image's paths mapped into the staging dir."""
        return [a.replace(IMAGE_ROOT, cls.root + IMAGE_ROOT) for a in argv]

    @classmethod
    def _spawn(cls, argv, log):
        with open(log, "w") as f:
            p = subprocess.Popen(argv, stdout=f, stderr=subprocess.STDOUT)
        cls.procs.append(p)
        return p

    @staticmethod
    def _wait(cond, seconds):
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            if cond():
                return True
            time.sleep(0.2)
        return False

    @classmethod
    def _traffic(cls, steps_by_policy):
        client = cls.staged([IMAGE_ROOT + "bin/vla-client"])[0]
        for policy, n in steps_by_policy.items():
            r = run([client, f"--server={cls.grpc}", "episode", "--frames=synthetic",
                     f"--instruction={INSTRUCTION}", "--unnorm_key=bridge_orig", f"--steps={n}",
                     f"--policy={policy}", "--json"], timeout=120)
            assert r.returncode == 0, f"episode ({policy}) failed:\n{r.stderr}"
            assert len(r.stdout.splitlines()) == n, r.stdout
            cls.steps[policy] += n
        bad = os.path.join(cls.tmp, "not-an-image.png")
        with open(bad, "w") as f:
            f.write("not a PNG")
        r = run([client, f"--server={cls.grpc}", "predict", f"--image={bad}",
                 f"--instruction={INSTRUCTION}"], timeout=60)
        assert r.returncode == 1 and "INVALID_ARGUMENT" in r.stderr, r.stderr
        cls.errors += 1

    @classmethod
    def _query(cls, expr):
        url = cls.prom + "/api/v1/query?" + urllib.parse.urlencode({"query": expr})
        reply = json.loads(http_get(url))
        assert reply["status"] == "success", reply
        return reply["data"]["result"]

    @classmethod
    def _up(cls):
        try:
            return [float(s["value"][1]) for s in cls._query('up{job="vla-server"}')] == [1.0]
        except OSError:
            return False

    @classmethod
    def _scraped_steps(cls):
        res = cls._query('sum(vla_step_duration_seconds_count{job="vla-server", stage="total"})')
        return int(float(res[0]["value"][1])) if res else -1

    def value(self, expr):
        res = self._query(expr)
        self.assertEqual(len(res), 1, f"{expr}: {res}")
        return float(res[0]["value"][1])

    def live_metrics(self):
        return http_get(f"http://{self.metrics}/metrics")

    def test_healthcheck_command_reports_serving(self):
        argv = self.staged(HEALTHCHECK) + [f"--server={self.grpc}"]
        r = run(argv, timeout=30)
        self.assertEqual((r.returncode, r.stdout.strip()), (0, "SERVING"), r.stderr)
        r = run(argv + ["--service=no.such.Service"], timeout=30)
        self.assertEqual(r.returncode, 1)
        self.assertIn("NOT_FOUND", r.stderr)
        r = run(self.staged(HEALTHCHECK) + [f"--server=127.0.0.1:{free_port()}", "--timeout_s=1"],
                timeout=30)
        self.assertEqual(r.returncode, 1, "nothing listens there")

    def test_staged_runtime_packages(self):
        pkgs = read(os.path.join(self.root, IMAGE_ROOT.lstrip("/"), "runtime-packages.txt")).split()
        self.assertIn("libgrpc++1.51", pkgs)
        self.assertEqual([p for p in pkgs if p.endswith("-dev")], [])
        r = run(["dpkg-query", "-W", "-f=${Package}\n", *pkgs], timeout=30)
        self.assertEqual(sorted(r.stdout.split()), sorted(pkgs), r.stderr)

    def test_promtool_check_metrics(self):
        r = run(["promtool", "check", "metrics"], input=self.live_metrics(), timeout=30)
        self.assertEqual(r.returncode, 0, r.stdout + r.stderr)

    def test_step_latency_and_reuse_scraped(self):
        total = sum(self.steps.values())
        for stage in ("total", "queue", "decode_image", "preprocess", "vision", "selection", "prefill",
                      "decode"):
            self.assertEqual(
                self.value(f'vla_step_duration_seconds_count{{job="vla-server", stage="{stage}"}}'),
                total, stage)
        self.assertGreater(self.value('vla_step_duration_seconds_sum{stage="total"}'), 0)
        self.assertEqual(self.value('vla_step_duration_seconds_bucket{stage="total", le="+Inf"}'),
                         total)
        for policy, n in self.steps.items():
            self.assertEqual(self.value(f'vla_reuse_ratio_count{{policy="{policy}"}}'), n)
        self.assertGreater(self.value('vla_reuse_ratio_sum{policy="infoentropy"}'), 0)
        self.assertEqual(self.value('vla_reuse_ratio_sum{policy="none"}'), 0)
        self.assertEqual(self.value('vla_requests_total{rpc="Predict", code="INVALID_ARGUMENT"}'),
                         self.errors)
        # Prometheus holds what the server reports now (no traffic since the last scrape).
        text = self.live_metrics()
        for name in ("vla_prefill_flops_total", "vla_prefill_flops_full_total"):
            for policy in self.steps:
                m = re.search(rf'^{name}{{policy="{policy}"}} (\S+)$', text, re.M)
                self.assertIsNotNone(m, f"{name} {policy}")
                self.assertEqual(self.value(f'{name}{{policy="{policy}"}}'), float(m.group(1)))

    def test_prefill_flops_saved_by_reuse(self):
        saved = ('sum by (policy) (vla_prefill_flops_full_total) - '
                 'sum by (policy) (vla_prefill_flops_total)')
        by_policy = {s["metric"]["policy"]: float(s["value"][1]) for s in self._query(saved)}
        self.assertEqual(by_policy["none"], 0)
        self.assertGreater(by_policy["infoentropy"], 0)

    def test_alert_rules_loaded_and_evaluated(self):
        def rules_now():
            groups = json.loads(http_get(self.prom + "/api/v1/rules"))["data"]["groups"]
            return {r["name"]: r for g in groups for r in g["rules"]}

        rules = rules_now()
        alerts = dict(alert_expressions(os.path.join(DEPLOY, "prometheus/alerts.yml")))
        self.assertEqual(set(rules), set(alerts))
        for name, r in rules.items():
            self.assertEqual(r["health"], "ok", f"{name}: {r.get('lastError')}")
            # Pending (or firing) exactly when its expression selects something now; on this
            # CPU server the p99 and the client-error share (the rejected Predicts) may cross
            # their GPU-fleet thresholds, which is the rules working. The rule's state is from
            # its last evaluation (every 1 s) and the query is of now, so a scrape between the
            # two can make them differ for a moment: agreement must be reached within 10 s.
            def agree():
                state = rules_now()[name]["state"]
                return (state != "inactive") == bool(self._query(alerts[name]))

            self.assertTrue(self._wait(agree, 10),
                            f"{name}: state {rules_now()[name]['state']}, expression selects "
                            f"{self._query(alerts[name])}")
        self.assertEqual(rules["VlaServerDown"]["state"], "inactive")
        self.assertEqual(rules["VlaServerErrors"]["state"], "inactive")
        self.assertEqual(rules["VlaKvCacheNearFull"]["state"], "inactive")

    def test_alert_rules_name_only_exported_metrics(self):
        exported = exported_names(self.live_metrics()) | {"up"}  # up: Prometheus' own
        for name, expr in alert_expressions(os.path.join(DEPLOY, "prometheus/alerts.yml")):
            self.assertEqual(metric_names(expr) - exported, set(), name)

    def test_dashboard_names_only_exported_metrics(self):
        dashboard = json.loads(read(os.path.join(DEPLOY, "grafana/dashboards/vla-server.json")))
        exported = exported_names(self.live_metrics())
        queries = dashboard_queries(dashboard)
        self.assertGreaterEqual(len(queries), 15)
        seen = set()
        for title, expr in queries:
            names = metric_names(expr)
            self.assertTrue(names, f"{title}: no metric in {expr}")
            self.assertEqual(names - exported, set(), title)
            seen |= names
        for required in ("vla_step_duration_seconds_bucket", "vla_reuse_ratio_sum",
                         "vla_prefill_flops_full_total", "vla_sessions_active",
                         "vla_kv_cache_bytes", "vla_requests_total"):
            self.assertIn(required, seen)

    def test_dashboard_queries_return_finite_data(self):
        dashboard = json.loads(read(os.path.join(DEPLOY, "grafana/dashboards/vla-server.json")))
        for title, expr in dashboard_queries(dashboard):
            if expr.startswith("label_values("):
                continue
            q = expr.replace("$__rate_interval", "1m").replace("$instance", ".*")
            res = self._query(q)
            self.assertTrue(res, f"{title}: {q} returned nothing")
            for s in res:
                self.assertTrue(math.isfinite(float(s["value"][1])), f"{title}: {q} -> {s}")


class TlsHealthProbeTest(unittest.TestCase):
    """The image's HEALTHCHECK probe against a mutual-TLS + bearer-token server: health needs
    no token, but the probe must speak the port's TLS (vla-client's --tls_* flags)."""

    def test_probe_speaks_tls_and_needs_no_token(self):
        probe = os.path.join(BUILD, "bin", "vla-health-probe")
        with tempfile.TemporaryDirectory(prefix="vla-deploy-tls-") as tmp:
            pki = os.path.join(tmp, "pki")
            r = run([os.path.join(SRC, "tests", "e2e", "make_test_pki.sh"), pki], timeout=60)
            self.assertEqual(r.returncode, 0, r.stderr)
            tokens = os.path.join(tmp, "tokens.txt")
            with open(tokens, "w") as f:
                f.write("robot-a 0123456789abcdef0123\n")
            server, addrs = start_server(
                [os.path.join(BUILD, "bin", "vla-server"), "--listen=127.0.0.1:0",
                 "--metrics_listen=", "--device=cpu",
                 f"--tls_cert={pki}/server.pem", f"--tls_key={pki}/server.key",
                 f"--tls_client_ca={pki}/ca.pem", f"--auth_tokens_file={tokens}"], tmp, "tls")
            try:
                target = "--server=localhost:" + addrs["grpc"].rsplit(":", 1)[1]
                mtls = [f"--tls_ca={pki}/ca.pem", f"--tls_cert={pki}/client-a.pem",
                        f"--tls_key={pki}/client-a.key"]
                ok = run([probe, target, *mtls], timeout=30)
                self.assertEqual((ok.returncode, ok.stdout.strip()), (0, "SERVING"), ok.stderr)
                plain = run([probe, target, "--timeout_s=2"], timeout=30)
                self.assertEqual(plain.returncode, 1, "a plaintext probe of a TLS port")
                no_cert = run([probe, target, f"--tls_ca={pki}/ca.pem", "--timeout_s=2"], timeout=30)
                self.assertEqual(no_cert.returncode, 1, "mutual TLS without a client certificate")
            finally:
                stop(server)


def strategic_merge(dst, patch):
    """The part of Kubernetes' strategic merge the overlays use: maps merge key by key, lists of
    maps with a "name" merge by name, other values replace."""
    for key, value in patch.items():
        if isinstance(value, dict) and isinstance(dst.get(key), dict):
            strategic_merge(dst[key], value)
        elif (isinstance(value, list) and isinstance(dst.get(key), list) and value
              and all(isinstance(v, dict) and "name" in v for v in value + dst[key])):
            by_name = {d["name"]: d for d in dst[key]}
            for v in value:
                if v["name"] in by_name:
                    strategic_merge(by_name[v["name"]], v)
                else:
                    dst[key].append(copy.deepcopy(v))
        else:
            dst[key] = copy.deepcopy(value)


def json_patch(doc, ops):
    """RFC 6902 "add" and "replace" (the ops the overlays use; "-" appends to a list)."""
    for op in ops:
        *parents, last = [int(p) if p.isdigit() else p for p in op["path"].split("/")[1:]]
        node = doc
        for p in parents:
            node = node[p]
        if op["op"] == "add" and last == "-":
            node.append(copy.deepcopy(op["value"]))
        elif op["op"] in ("add", "replace"):
            if op["op"] == "replace":
                node[last]  # must exist
            node[last] = copy.deepcopy(op["value"])
        else:
            raise AssertionError(f"unsupported op {op}")


class KubernetesTlsOverlayTest(unittest.TestCase):
    """deploy/k8s/tls applied to the base Deployment by hand (kubectl is not installed here):
    the flags it adds are the server's, its Secret is mounted where the flags point, and its exec
    probes, run as written (paths mapped to the build and a throwaway PKI), answer SERVING from a
    server started with the overlay's TLS flags."""

    def overlay_deployment(self):
        tdir = os.path.join(DEPLOY, "k8s", "tls")
        kz = yaml.safe_load(read(os.path.join(tdir, "kustomization.yaml")))
        self.assertEqual(kz["resources"], ["../base"])
        (dep,) = [d for d in yaml.safe_load_all(read(os.path.join(DEPLOY, "k8s", "base",
                                                                  "deployment.yaml")))]
        for p in kz["patches"]:
            patch = yaml.safe_load(read(os.path.join(tdir, p["path"])))
            if "target" in p:
                self.assertEqual(p["target"], {"kind": dep["kind"], "name": dep["metadata"]["name"]})
                json_patch(dep, patch)
            else:
                self.assertEqual((patch["kind"], patch["metadata"]["name"]),
                                 (dep["kind"], dep["metadata"]["name"]))
                strategic_merge(dep, patch)
        return dep

    def test_overlay_flags_mount_and_exec_probes(self):
        dep = self.overlay_deployment()
        pod = dep["spec"]["template"]["spec"]
        (c,) = pod["containers"]
        self.assertEqual(flags_in(c["args"]) - server_flags(), set())
        tls_args = [a for a in c["args"] if a.startswith("--tls")]
        self.assertEqual(sorted(a.split("=")[0] for a in tls_args), ["--tls_cert", "--tls_key"])
        (mount,) = [m for m in c["volumeMounts"] if m["name"] == "tls"]
        (vol,) = [v for v in pod["volumes"] if v["name"] == "tls"]
        self.assertTrue(mount["readOnly"])
        self.assertEqual(vol["secret"]["secretName"], "vla-server-tls")
        self.assertEqual(pod["securityContext"]["fsGroup"], pod["securityContext"]["runAsGroup"])
        files = {"tls.crt": "server.pem", "tls.key": "server.key", "ca.crt": "ca.pem"}
        for a in tls_args:
            path = a.split("=", 1)[1]
            self.assertEqual(os.path.dirname(path), mount["mountPath"], a)
            self.assertIn(os.path.basename(path), files, a)
        probe_bin = IMAGE_ROOT + "bin/vla-health-probe"
        for name in ("startupProbe", "readinessProbe", "livenessProbe"):
            probe = c[name]
            self.assertNotIn("grpc", probe, name)
            cmd = probe["exec"]["command"]
            self.assertEqual(cmd[0], probe_bin, name)
            self.assertEqual(flag_value(cmd, "server").rsplit(":", 1)[1], str(GRPC_PORT), name)
            self.assertLess(int(flag_value(cmd, "timeout_s")), probe["timeoutSeconds"], name)

        # The exec probes, as written, against a server started with the overlay's TLS flags.
        with tempfile.TemporaryDirectory(prefix="vla-deploy-k8s-tls-") as tmp:
            pki = os.path.join(tmp, "pki")
            r = run([os.path.join(SRC, "tests", "e2e", "make_test_pki.sh"), pki], timeout=60)
            self.assertEqual(r.returncode, 0, r.stderr)

            def local(arg):
                for secret_file, pki_file in files.items():
                    arg = arg.replace(f"{mount['mountPath']}/{secret_file}",
                                      os.path.join(pki, pki_file))
                return arg.replace(IMAGE_ROOT + "bin/", os.path.join(BUILD, "bin") + "/")

            server, addrs = start_server(
                [os.path.join(BUILD, "bin", "vla-server"), "--listen=127.0.0.1:0",
                 "--metrics_listen=", "--device=cpu", *[local(a) for a in tls_args]], tmp,
                "k8s-tls")
            try:
                port = addrs["grpc"].rsplit(":", 1)[1]
                for name in ("startupProbe", "readinessProbe", "livenessProbe"):
                    cmd = [local(a) for a in c[name]["exec"]["command"]]
                    cmd = [a.replace(f":{GRPC_PORT}", f":{port}") if a.startswith("--server=")
                           else a for a in cmd]
                    r = run(cmd, timeout=30)
                    self.assertEqual((r.returncode, r.stdout.strip()), (0, "SERVING"),
                                     f"{name}: {cmd}\n{r.stderr}")
            finally:
                stop(server)


if __name__ == "__main__":
    unittest.main()
