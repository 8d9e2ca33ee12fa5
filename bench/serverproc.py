"""What the bench scripts share: the server binary on port 0, and its RSS."""

from __future__ import annotations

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


def start(binary, extra: list[str]) -> tuple[subprocess.Popen, dict[str, str]]:
    """The server on 127.0.0.1 port 0 with `extra` flags; the process and the addresses it
    logged ({"grpc": ..., "http": ...})."""
    proc = subprocess.Popen([str(binary), "--grpc-addr", "127.0.0.1:0", "--http-addr", "127.0.0.1:0", *extra],
                            stderr=subprocess.PIPE, text=True)
    found: dict[str, str] = {}

    def read():
        for line in proc.stderr:
            m = re.search(r"(grpc|http) listening on (\S+)", line)
            if m:
                found[m.group(1)] = m.group(2)

    threading.Thread(target=read, daemon=True).start()
    deadline = time.time() + 60
    while len(found) < 2:
        if time.time() > deadline or proc.poll() is not None:
            proc.kill()
            raise SystemExit("the server did not start")
        time.sleep(0.05)
    return proc, found
