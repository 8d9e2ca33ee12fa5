"""A trained FaceNet back from an exported model folder, to fine-tune a shipped model.

The repository ships models as ONNX (MODELS.md), not as torch checkpoints, and the export
folds each batch norm into the convolution before it (eval mode, constant folding). This
module reads `window.onnx` (the whole network) back into a `FaceNet`:

- convolutions, dense layers and the GRU are taken in graph order and matched to the
  torch modules in module order, checked by shape (ONNX's GRU gates are z, r, h where
  torch's are r, z, n, and ONNX dense weights may be stored transposed);
- a folded convolution W x + b gets its batch norm back as running statistics of W x
  measured on the caller's data (`calibrate`), gamma = sqrt(var + eps) and
  beta = b + mean: in eval mode that is exactly W x + b again, and in training mode the
  batch statistics start where the running ones are, so a fine-tune starts from the
  shipped model's behaviour instead of a shifted one.

`load` checks the result against onnxruntime on the same input before returning it.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .model import HIDDEN, FaceNet, WindowNet, state_size


def _convs_and_norms(net: FaceNet) -> list[tuple[nn.Conv2d, nn.BatchNorm2d | None]]:
    """Every convolution in forward order, each with the batch norm that follows it."""
    out = []
    for seq in (net.column.layers, net.frame.temporal):
        for m in seq:
            if isinstance(m, nn.Sequential):
                out.append((m[0], m[1]))
            elif isinstance(m, nn.Conv2d):
                out.append((m, None))
    return out


def _dense(net: FaceNet) -> list[nn.Linear]:
    f = net.frame
    return [f.dense1, f.dense2, f.rotation, f.expression]


def _initializers(graph) -> dict[str, np.ndarray]:
    from onnx import numpy_helper
    values = {t.name: numpy_helper.to_array(t) for t in graph.initializer}
    for node in graph.node:
        if node.op_type == "Constant":
            values[node.output[0]] = numpy_helper.to_array(node.attribute[0].t)
    return values


def read_window(folder: Path) -> tuple[FaceNet, dict]:
    """FaceNet with the folder's weights, batch norms as identities over the folded
    biases (exact in eval mode, not yet calibrated for training); and the manifest."""
    import onnx
    folder = Path(folder)
    manifest = json.loads((folder / "manifest.json").read_text())
    arch = manifest["architecture"]
    if arch != "gru":
        raise ValueError(f"{folder}: only CNN+GRU folders can be read back, not {arch!r}")
    graph = onnx.load(str(folder / manifest["graphs"]["window"]["file"])).graph
    values = _initializers(graph)
    net = FaceNet(arch)
    convs = [n for n in graph.node if n.op_type == "Conv"]
    dense = [n for n in graph.node if n.op_type in ("Gemm", "MatMul")]
    grus = [n for n in graph.node if n.op_type == "GRU"]
    targets = _convs_and_norms(net)
    if len(convs) != len(targets) or len(grus) != 1:
        raise ValueError(f"{folder}: {len(convs)} convolutions and {len(grus)} GRUs, "
                         f"expected {len(targets)} and 1: not the paper's network")
    with torch.no_grad():
        for node, (conv, norm) in zip(convs, targets):
            w = values[node.input[1]]
            if tuple(w.shape) != tuple(conv.weight.shape):
                raise ValueError(f"{folder}: convolution {node.name} is {w.shape}, expected {tuple(conv.weight.shape)}")
            conv.weight.copy_(torch.from_numpy(w.copy()))
            b = values[node.input[2]] if len(node.input) > 2 else np.zeros(w.shape[0], np.float32)
            if norm is None:
                conv.bias.copy_(torch.from_numpy(b.copy()))
            else:
                norm.weight.fill_(1.0)
                norm.bias.copy_(torch.from_numpy(b.copy()))
                norm.running_mean.zero_()
                norm.running_var.fill_(1.0 - norm.eps)
        _read_dense(folder, dense, list(graph.node), values, _dense(net))
        _read_gru(grus[0], values, net.frame.rnn)
    return net, manifest


def _read_dense(folder, nodes, all_nodes, values, layers: list[nn.Linear]) -> None:
    """Dense layers as Gemm (weight [out,in] with transB) or MatMul (+Add, weight [in,out])."""
    found = []
    for node in nodes:
        w = values.get(node.input[1])
        if w is None:
            continue
        if node.op_type == "Gemm":
            trans_b = next((a.i for a in node.attribute if a.name == "transB"), 0)
            found.append((w if trans_b else w.T, values[node.input[2]]))
        else:
            add = None
            # the bias is the Add that consumes this MatMul's output
            for n in all_nodes:
                if n.op_type == "Add" and node.output[0] in n.input:
                    other = [i for i in n.input if i != node.output[0]][0]
                    add = values.get(other)
            found.append((w.T, add if add is not None else np.zeros(w.shape[1], np.float32)))
    if len(found) != len(layers):
        raise ValueError(f"{folder}: {len(found)} dense layers, expected {len(layers)}")
    # Dense1 and Dense2 are HIDDEN x HIDDEN in graph order; the two heads follow, told apart by width.
    square = [f for f in found if f[0].shape == (HIDDEN, HIDDEN)]
    heads = {f[0].shape[0]: f for f in found if f[0].shape != (HIDDEN, HIDDEN)}
    ordered = square + [heads.get(layers[2].out_features), heads.get(layers[3].out_features)]
    for (w, b), layer in zip(ordered, layers):
        if w is None or tuple(w.shape) != tuple(layer.weight.shape):
            raise ValueError(f"{folder}: a dense layer does not match {tuple(layer.weight.shape)}")
        layer.weight.copy_(torch.from_numpy(np.array(w, dtype=np.float32)))
        layer.bias.copy_(torch.from_numpy(np.array(b, dtype=np.float32)))



def _read_gru(node, values, rnn: nn.GRU) -> None:
    """ONNX W [1,3H,I], R [1,3H,H], B [1,6H] in gate order z, r, h; torch's is r, z, n.
    Torch's GRU is exported with linear_before_reset = 1, which is torch's formula."""
    lbr = next((a.i for a in node.attribute if a.name == "linear_before_reset"), 0)
    if lbr != 1:
        raise ValueError("GRU exported without linear_before_reset: not torch's GRU")
    h = HIDDEN
    w, r, b = (values[node.input[i]][0] for i in (1, 2, 3))
    order = lambda a: np.concatenate([a[h : 2 * h], a[:h], a[2 * h : 3 * h]])  # noqa: E731 (z,r,h -> r,z,n)
    rnn.weight_ih_l0.copy_(torch.from_numpy(order(w).copy()))
    rnn.weight_hh_l0.copy_(torch.from_numpy(order(r).copy()))
    rnn.bias_ih_l0.copy_(torch.from_numpy(order(b[: 3 * h]).copy()))
    rnn.bias_hh_l0.copy_(torch.from_numpy(order(b[3 * h :]).copy()))


def calibrate(net: FaceNet, spectrograms) -> None:
    """Gives each batch norm of a `read_window` net the running statistics of its input on
    `spectrograms` (an iterable of [N,1,128,C] column batches) and the gamma and beta that
    keep its eval-mode output unchanged."""
    pairs = [(c, n) for c, n in _convs_and_norms(net) if n is not None]
    sums = {id(n): [0.0, 0.0, 0] for _, n in pairs}

    def hook(norm):
        def record(_module, inputs, _output):
            x = inputs[0].double()
            acc = sums[id(norm)]
            acc[0] = acc[0] + x.sum(dim=(0, 2, 3))
            acc[1] = acc[1] + (x * x).sum(dim=(0, 2, 3))
            acc[2] += x.numel() // x.shape[1]
        return record

    handles = [n.register_forward_hook(hook(n)) for _, n in pairs]
    net.eval()
    try:
        with torch.no_grad():
            for spec in spectrograms:
                feats = net.column(spec)
                if feats.shape[-1] >= 32:
                    # temporal layers see windows of 32 feature columns
                    windows = feats.unfold(3, 32, 8).permute(0, 3, 1, 2, 4).reshape(-1, 256, 1, 32)
                    net.frame.temporal(windows)
    finally:
        for h in handles:
            h.remove()
    with torch.no_grad():
        for _, n in pairs:
            s, ss, count = sums[id(n)]
            if count == 0:
                raise ValueError("calibration saw no data")
            mean = s / count
            var = (ss / count - mean * mean).clamp_min(0.0)
            # the BN was the identity over bias b: its input is W x + 0, so the stats are W x's
            n.running_mean.copy_(mean.float())
            n.running_var.copy_(var.float())
            n.bias.add_(mean.float())
            n.weight.copy_(torch.sqrt(var + n.eps).float())


def max_difference(net: FaceNet, folder: Path, frames: int = 6, seed: int = 0) -> float:
    """Largest difference between `net` (eval) and the folder's window.onnx under
    onnxruntime over a few steps of random windows, state carried."""
    import onnxruntime as ort
    manifest = json.loads((Path(folder) / "manifest.json").read_text())
    sess = ort.InferenceSession(str(Path(folder) / manifest["graphs"]["window"]["file"]),
                                providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(seed)
    s = state_size(net.arch)
    state = np.zeros((2, s), np.float32)
    tstate = torch.zeros(2, s)
    worst = 0.0
    whole = WindowNet(net.eval())
    with torch.no_grad():
        for _ in range(frames):
            spec = rng.uniform(0, 1, (2, 1, 128, 32)).astype(np.float32)
            rot, expr, state = sess.run(None, {"spectrogram": spec, "state": state})
            trot, texpr, tstate = whole(torch.from_numpy(spec), tstate)
            worst = max(worst, float(np.abs(rot - trot.numpy()).max()), float(np.abs(expr - texpr.numpy()).max()),
                        float(np.abs(state - tstate.numpy()).max()))
    return worst


TOLERANCE = 1e-4


def load(folder: Path, spectrograms) -> tuple[FaceNet, dict]:
    """The folder's network, batch norms calibrated on `spectrograms`, checked against
    onnxruntime; and its manifest."""
    net, manifest = read_window(folder)
    calibrate(net, spectrograms)
    diff = max_difference(net, folder)
    if diff > TOLERANCE:
        raise ValueError(f"{folder}: the network read back differs from onnxruntime by {diff:.2e}")
    return net, manifest
