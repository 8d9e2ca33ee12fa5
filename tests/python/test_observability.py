"""The alert rules (deploy/prometheus/alerts.yaml) pass promtool, and every metric they and
the Grafana dashboard (deploy/grafana/facestream.json) name is one a live server exports,
once it has done what each counts."""

import asyncio
import base64
import json
import os
import re
import shutil
import subprocess
import sys
import urllib.request

import yaml

from conftest import ROOT, spawn_server, stop_server

sys.path.insert(0, str(ROOT / "clients" / "python"))
import facestream  # noqa: E402

ALERTS = ROOT / "deploy" / "prometheus" / "alerts.yaml"
DASHBOARD = ROOT / "deploy" / "grafana" / "facestream.json"
# Named by the dashboard, exported by the kubelet rather than by facestream.
NOT_OURS = {"container_cpu_usage_seconds_total"}


def named_metrics():
    exprs = [r["expr"] for g in yaml.safe_load(ALERTS.read_text())["groups"] for r in g["rules"]]
    exprs += [t["expr"] for p in json.loads(DASHBOARD.read_text())["panels"] for t in p["targets"]]
    names = set()
    for e in exprs:
        names.update(re.findall(r"\b((?:facestream|container)_[a-z_]+)\b", e))
    return names


def test_the_alert_rules_pass_promtool():
    promtool = shutil.which("promtool")
    assert promtool, "promtool is not installed: run scripts/install-test-deps (Debian's prometheus)"
    r = subprocess.run([promtool, "check", "rules", str(ALERTS)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "SUCCESS: 6 rules found" in r.stdout


def test_every_metric_the_rules_and_the_dashboard_name_is_exported(tmp_path):
    names = named_metrics()
    assert {"facestream_frame_latency_seconds_bucket", "facestream_session_limit", "facestream_resumes_total",
            "facestream_panics_total"} <= names, names
    key = base64.b16encode(os.urandom(16)).decode()
    proc, found = spawn_server(["--max-sessions", "8", "--ready-max-sessions", "4", "--resume-key", key])
    try:
        pcm = b"\x00\x10" * 32000

        async def drive():
            target = f"grpc://{found['grpc']}"
            # A session with snapshots as it goes: frames, latency, batches, snapshots.
            async with facestream.connect(target, sample_rate=16000, snapshot_interval_ms=500) as s:
                await s.send(pcm)
                await s.end()
                await s.frames()
            # A bad config (an error), a token nobody issued (a refused resume), a panic.
            for options in ({"model": "nope"}, {"client_label": "fault:panic-in-session"}):
                try:
                    async with facestream.connect(target, sample_rate=16000, **options) as s:
                        await s.end()
                        await s.frames()
                except facestream.FacestreamError:
                    pass
            from facestream import _messages as m
            from facestream._transport import Credentials, GrpcConnection, Target
            conn = GrpcConnection(Target.parse(target), Credentials())
            await conn.send_config(m.SessionConfig(sample_rate=16000, encoding=1, resume_token="0" * 32))
            async for kind, _ in conn.events():
                assert kind == "error"
            await conn.close()
        asyncio.run(asyncio.wait_for(drive(), 60))
        page = urllib.request.urlopen(f"http://{found['http']}/metrics", timeout=10).read().decode()
    finally:
        stop_server(proc)
    exported = {line.split("{")[0].split(" ")[0] for line in page.splitlines() if line and not line.startswith("#")}
    missing = sorted(n for n in names - NOT_OURS if n not in exported)
    assert not missing, f"named by the rules or the dashboard, not exported: {missing}"
    assert 'facestream_session_limit{kind="max"} 8' in page and 'facestream_session_limit{kind="ready"} 4' in page
