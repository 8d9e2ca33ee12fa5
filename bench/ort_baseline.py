"""The baseline a user would write: onnxruntime on window.onnx, one frame per call,
batch 1, one thread, carrying the GRU state. Prints one JSON line of timings."""

import argparse
import json
import time

import numpy as np
import onnxruntime as ort


def main():
    p = argparse.ArgumentParser()
    p.add_argument("model_dir")
    p.add_argument("--seconds", type=float, default=3.0)
    args = p.parse_args()
    manifest = json.load(open(f"{args.model_dir}/manifest.json"))
    s = manifest["state_size"]
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    sess = ort.InferenceSession(f"{args.model_dir}/window.onnx", opts, providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(0)
    state = np.zeros((1, s), np.float32)
    times = []
    end = time.perf_counter() + args.seconds
    while time.perf_counter() < end or len(times) < 20:
        # A new window each frame, as a real stream has.
        x = rng.uniform(0, 1, (1, 1, 128, 32)).astype(np.float32)
        t = time.perf_counter()
        feeds = {"spectrogram": x}
        if s:
            feeds["state"] = state
        out = sess.run(None, feeds)
        times.append(time.perf_counter() - t)
        if s:
            state = out[2]
    us = np.array(times[5:]) * 1e6
    print(json.dumps({"frames": len(us), "median_us": float(np.median(us)), "p99_us": float(np.percentile(us, 99)),
                      "onnxruntime": ort.__version__, "dylib": dylib()}))


def dylib() -> str | None:
    """The libonnxruntime.so this wheel runs, for facestream's own ort backend rows."""
    import glob
    import os
    found = sorted(glob.glob(os.path.join(os.path.dirname(ort.__file__), "capi", "libonnxruntime.so*")))
    return found[0] if found else None


if __name__ == "__main__":
    main()
