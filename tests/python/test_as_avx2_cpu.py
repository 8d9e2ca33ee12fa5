"""scripts/as-avx2-cpu: a command run through it takes the code an AVX2-only CPU takes
(BENCHMARKS.md's AVX2-only table is measured so), and refuses where it cannot hide
AVX-512 rather than run the AVX-512 code."""

import json
import subprocess
import wave

import numpy as np

from conftest import BIN, ROOT

SCRIPT = ROOT / "scripts" / "as-avx2-cpu"
BENCH = BIN.parent / "facestream-bench"
FLAGS = set(open("/proc/cpuinfo").read().split())


def run(*cmd, hidden):
    return subprocess.run([str(SCRIPT), *map(str, cmd)] if hidden else list(map(str, cmd)),
                          capture_output=True, text=True, timeout=300)


def bench_paths(out):
    """The kernel paths the bench's table has rows for, and the peak's registers."""
    head = out.splitlines()[0]
    rows = [line for line in out.splitlines() if line.startswith("| facestream split path (")]
    return head, {r.split("(")[1].split(")")[0] for r in rows}


def test_the_bench_and_the_server_run_the_avx2_path_with_avx512_hidden(tmp_path):
    if "cpuid_fault" not in FLAGS:
        # Nothing can be hidden here: the script must say so and run nothing.
        r = run("true", hidden=True)
        assert r.returncode == 97 and "CPUID faulting" in r.stderr, r
        return
    assert "avx2" in FLAGS and "fma" in FLAGS, "every machine this project runs on has AVX2+FMA"
    args = [BENCH, "--seconds", "0.05", "--sessions", "1", "--no-baseline"]
    hidden = run(*args, hidden=True)
    assert hidden.returncode == 0, hidden.stderr
    head, paths = bench_paths(hidden.stdout)
    assert "(avx2+fma)" in head, head
    assert paths == {"avx2+fma", "portable"}, paths
    if "avx512f" in FLAGS:
        # The same bench without the script sees AVX-512F: the check above can fail.
        seen = run(*args, hidden=False)
        assert seen.returncode == 0, seen.stderr
        assert "avx512f" in bench_paths(seen.stdout)[1]
    # The server's automatic choice with AVX-512 hidden is the AVX2 path: its frames are
    # those of --kernel avx2 without the script, to the bit.
    wav = tmp_path / "noise.wav"
    with wave.open(str(wav), "wb") as w:
        w.setnchannels(1)
        w.setsampwidth(2)
        w.setframerate(16000)
        w.writeframes((np.random.default_rng(0).standard_normal(16000) * 3000).astype("<i2").tobytes())
    auto = run(BIN, "animate", wav, "-o", tmp_path / "auto.json", hidden=True)
    avx2 = run(BIN, "animate", wav, "-o", tmp_path / "avx2.json", "--kernel", "avx2", hidden=False)
    assert auto.returncode == 0 and avx2.returncode == 0, (auto.stderr, avx2.stderr)
    def frames(name):
        # Everything but `latency`, the wall time each frame took.
        return [{k: v for k, v in f.items() if k != "latency"}
                for f in json.loads((tmp_path / name).read_text())["frames"]]
    a, b = frames("auto.json"), frames("avx2.json")
    assert len(a) == 30 and a == b
    # And --kernel avx512 is refused there, as on a CPU without it.
    refused = run(BIN, "animate", wav, "-o", tmp_path / "x.json", "--kernel", "avx512", hidden=True)
    assert refused.returncode != 0 and "avx512" in refused.stderr, refused
