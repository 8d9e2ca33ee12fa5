"""The CNN+RNN network of Pham, Wang and Pavlovic (2018), Table I (MODELS.md).

The network is split where serving splits it: `ColumnNet` (Conv1-Conv5 with their pools)
acts on each spectrogram column alone, so a column's features are computed once and
reused by every window that holds it; `FrameNet` (Pool5 onward) turns a 32-column window
of features and the recurrent state into one frame. Training uses the same split (the
"column trick"): Conv1-5 run once over all columns of an utterance and the windows are
gathered from their output.
"""

from __future__ import annotations

import torch
from torch import nn

ARCHITECTURES = ("static", "gru", "lstm")
FEATURE_CHANNELS = 256
HIDDEN = 256
ROTATION = 3
EXPRESSION = 46


def state_size(arch: str) -> int:
    return {"static": 0, "gru": HIDDEN, "lstm": 2 * HIDDEN}[arch]


def _conv_bn(cin: int, cout: int, kernel, stride, padding) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, kernel, stride, padding, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


class ColumnNet(nn.Module):
    """[N,1,128,C] -> [N,256,1,C]; no operation mixes columns."""

    def __init__(self) -> None:
        super().__init__()
        self.layers = nn.Sequential(
            _conv_bn(1, 64, (3, 1), (2, 1), (1, 0)),
            nn.MaxPool2d((2, 1), (2, 1)),
            _conv_bn(64, 96, (3, 1), (2, 1), (1, 0)),
            nn.MaxPool2d((2, 1), (2, 1)),
            _conv_bn(96, 128, (3, 1), (2, 1), (1, 0)),
            _conv_bn(128, 160, (3, 1), (2, 1), (1, 0)),
            _conv_bn(160, 256, (2, 1), (2, 1), (0, 0)),
        )

    def forward(self, spec: torch.Tensor) -> torch.Tensor:
        return self.layers(spec)


class FrameNet(nn.Module):
    """Pool5 onward: a window of column features (+ state) -> rotation, expression (+ state)."""

    def __init__(self, arch: str, dropout: float = 0.0) -> None:
        super().__init__()
        if arch not in ARCHITECTURES:
            raise ValueError(f"unknown architecture {arch!r}; expected one of {ARCHITECTURES}")
        self.arch = arch
        self.temporal = nn.Sequential(
            nn.MaxPool2d((1, 2), (1, 2)),
            _conv_bn(256, 256, (1, 3), (1, 2), (0, 1)),
            _conv_bn(256, 256, (1, 3), (1, 2), (0, 1)),
            nn.Conv2d(256, 256, (1, 4), (1, 4)),
        )
        self.dense1 = nn.Linear(256, HIDDEN)
        self.drop = nn.Dropout(dropout)
        if arch == "gru":
            self.rnn = nn.GRU(HIDDEN, HIDDEN)
        elif arch == "lstm":
            self.rnn = nn.LSTM(HIDDEN, HIDDEN)
        else:
            self.rnn = None
        self.dense2 = nn.Linear(HIDDEN, HIDDEN)
        self.rotation = nn.Linear(HIDDEN, ROTATION)
        self.expression = nn.Linear(HIDDEN, EXPRESSION)
        # When a list, the dense layers' pre-activations are appended to it (training
        # reads them to keep the tanh layers out of saturation).
        self.preactivations: list | None = None

    def encode(self, windows: torch.Tensor) -> torch.Tensor:
        """[N,256,1,32] -> [N,256] (everything before the recurrent layer)."""
        x = self.dense1(self.temporal(windows).flatten(1))
        if self.preactivations is not None:
            self.preactivations.append(x)
        return self.drop(torch.tanh(x))

    def heads(self, h: torch.Tensor):
        y = self.dense2(h)
        if self.preactivations is not None:
            self.preactivations.append(y)
        y = self.drop(torch.tanh(y))
        return torch.tanh(self.rotation(y)), torch.sigmoid(self.expression(y))

    def recur(self, x: torch.Tensor, state: torch.Tensor | None):
        """x [T,B,256] over time; state [B,S] or None (zeros). Returns (h [T,B,256], state)."""
        if self.rnn is None:
            return x, state
        b = x.shape[1]
        if state is None:
            state = x.new_zeros(b, state_size(self.arch))
        if self.arch == "gru":
            out, hn = self.rnn(x, state.unsqueeze(0))
            return out, hn.squeeze(0)
        h0, c0 = state[:, :HIDDEN], state[:, HIDDEN:]
        out, (hn, cn) = self.rnn(x, (h0.unsqueeze(0).contiguous(), c0.unsqueeze(0).contiguous()))
        return out, torch.cat([hn.squeeze(0), cn.squeeze(0)], dim=1)

    def forward(self, windows: torch.Tensor, state: torch.Tensor | None = None):
        """One step for a batch of sessions: windows [N,256,1,32], state [N,S]."""
        x = self.encode(windows).unsqueeze(0)
        h, state = self.recur(x, state)
        rot, expr = self.heads(h.squeeze(0))
        return rot, expr, state


class FaceNet(nn.Module):
    def __init__(self, arch: str, dropout: float = 0.0) -> None:
        super().__init__()
        self.arch = arch
        self.column = ColumnNet()
        self.frame = FrameNet(arch, dropout)

    def sequence(self, cols: torch.Tensor, index: torch.Tensor, tbptt: int = 0, hidden: bool = False):
        """Whole utterances with the column trick.

        cols [B,1,128,C] (all columns of each utterance, padded), index [B,T,32] into C.
        Gradients through the recurrent state are cut every `tbptt` frames (0: never).
        Returns rotation [B,T,3], expression [B,T,46], and with `hidden` also the
        recurrent layer's output [B,T,256] (what training's viseme head reads).
        """
        b, t, w = index.shape
        feats = self.column(cols).squeeze(2)  # [B,256,C]
        gathered = torch.gather(
            feats.unsqueeze(2).expand(b, FEATURE_CHANNELS, t, feats.shape[-1]),
            3,
            index.unsqueeze(1).expand(b, FEATURE_CHANNELS, t, w),
        )  # [B,256,T,32]
        windows = gathered.permute(0, 2, 1, 3).reshape(b * t, FEATURE_CHANNELS, 1, w)
        x = self.frame.encode(windows).reshape(b, t, HIDDEN).transpose(0, 1)  # [T,B,256]
        if self.frame.rnn is None:
            h = x
        else:
            chunk = tbptt if tbptt > 0 else t
            outs, state = [], None
            for s in range(0, t, chunk):
                if state is not None:
                    state = state.detach()
                o, state = self.frame.recur(x[s : s + chunk], state)
                outs.append(o)
            h = torch.cat(outs, dim=0)
        h = h.transpose(0, 1)  # [B,T,256]
        rot, expr = self.frame.heads(h.reshape(b * t, HIDDEN))
        rot, expr = rot.reshape(b, t, ROTATION), expr.reshape(b, t, EXPRESSION)
        return (rot, expr, h) if hidden else (rot, expr)


class WindowNet(nn.Module):
    """The whole network on one window: [N,1,128,32] + state -> outputs (window.onnx)."""

    def __init__(self, net: FaceNet) -> None:
        super().__init__()
        self.column = net.column
        self.frame = net.frame

    def forward(self, spec: torch.Tensor, state: torch.Tensor | None = None):
        return self.frame(self.column(spec), state)


def multiply_adds() -> dict:
    """Multiply-adds per frame of each part, for the manifest and the benchmarks."""
    conv = lambda cin, cout, k, f, t: cin * cout * k * f * t  # noqa: E731
    column = (
        conv(1, 64, 3, 64, 1) + conv(64, 96, 3, 16, 1) + conv(96, 128, 3, 4, 1)
        + conv(128, 160, 3, 2, 1) + conv(160, 256, 2, 1, 1)
    )
    frame = conv(256, 256, 3, 1, 8) + conv(256, 256, 3, 1, 4) + conv(256, 256, 4, 1, 1)
    frame += 256 * HIDDEN + 3 * HIDDEN * HIDDEN * 2 + HIDDEN * HIDDEN + HIDDEN * (ROTATION + EXPRESSION)
    return {"column_per_column": column, "frame": frame, "window": 32 * column + frame}
