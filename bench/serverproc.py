"""What the bench scripts share: the server binary on port 0, and its RSS."""

from __future__ import annotations

import os
import re
import subprocess
import threading
import time
from pathlib import Path


def rss_kib(pid: int) -> int:
    """Resident set size of a process, KiB (/proc/PID/status VmRSS)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise RuntimeError("no VmRSS")


def start(binary, extra: list[str], listeners=("grpc", "http"),
          env: dict[str, str] | None = None, grpc: str = "127.0.0.1:0",
          http: str = "127.0.0.1:0") -> tuple[subprocess.Popen, dict[str, str]]:
    """The server on 127.0.0.1 port 0 (or the `grpc` and `http` addresses given, to start
    a replica again where it was) with `extra` flags (and `env` added to the environment);
    the process and the addresses its `listeners` logged ({"grpc": ..., "http": ...}).
    SystemExit when it does not start within a minute."""
    proc = subprocess.Popen([str(binary), "--grpc-addr", grpc, "--http-addr", http, *extra],
                            stderr=subprocess.PIPE, text=True, env={**os.environ, **(env or {})})
    found: dict[str, str] = {}

    def read():
        for line in proc.stderr:
            m = re.search(r"(grpc|http|a2f|metrics) listening on (\S+)", line)
            if m:
                found[m.group(1)] = m.group(2)

    threading.Thread(target=read, daemon=True).start()
    deadline = time.time() + 60
    while len(found) < len(listeners):
        if time.time() > deadline or proc.poll() is not None:
            proc.kill()
            raise SystemExit(f"the server did not start: {found}")
        time.sleep(0.05)
    return proc, found
