"""The server's retarget maps (`server/rigs/arkit52.map`), read in Python to score a model
in ARKit space and to write a model folder's own map.

The format and its grammar are the server's (`server/src/rig.rs` module docs): one
`arkitName = formula` line per ARKit channel, formulas of model channels, numbers in
[0, 4], `+ - *`, parentheses, `min(...)`, `max(...)` and the ARKit channels earlier lines
made, each line clamped to [0, 1] in file order. The server checks ARKit's names; here a
map is only evaluated, over whole utterances at once. `tests/python` holds this reader to
the server's `animate --rig arkit52` frame for frame.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Callable

import numpy as np

BUILTIN = Path(__file__).resolve().parents[2] / "server" / "rigs" / "arkit52.map"
MAX_NUMBER = 4.0
_TOKEN = re.compile(r"\s*(?:(?P<num>[0-9.]+)|(?P<name>[A-Za-z_][A-Za-z0-9_]*)|(?P<op>[-+*(),]))")

Formula = Callable[[np.ndarray, dict], np.ndarray]


class _Reader:
    def __init__(self, text: str, channels: dict[str, int], made: dict) -> None:
        self.tokens, pos = [], 0
        text = text.rstrip()
        while pos < len(text):
            m = _TOKEN.match(text, pos)
            if m is None or m.end() == pos:
                raise ValueError(f"{text[pos:].strip()[:1]!r} cannot start a term")
            self.tokens.append((m.lastgroup, m.group(m.lastgroup)))
            pos = m.end()
        self.at, self.channels, self.made = 0, channels, made

    def peek(self):
        return self.tokens[self.at] if self.at < len(self.tokens) else (None, None)

    def eat(self, op: str) -> bool:
        if self.peek() == ("op", op):
            self.at += 1
            return True
        return False

    def formula(self) -> Formula:
        e = self.product()
        while True:
            if self.eat("+"):
                a, b = e, self.product()
                e = lambda w, out, a=a, b=b: a(w, out) + b(w, out)  # noqa: E731
            elif self.eat("-"):
                a, b = e, self.product()
                e = lambda w, out, a=a, b=b: a(w, out) - b(w, out)  # noqa: E731
            else:
                return e

    def product(self) -> Formula:
        e = self.factor()
        while self.eat("*"):
            a, b = e, self.factor()
            e = lambda w, out, a=a, b=b: a(w, out) * b(w, out)  # noqa: E731
        return e

    def factor(self) -> Formula:
        kind, text = self.peek()
        if kind is None:
            raise ValueError("the formula ends where a term should be")
        self.at += 1
        if kind == "op" and text == "(":
            e = self.formula()
            if not self.eat(")"):
                raise ValueError("a '(' is not closed")
            return e
        if kind == "num":
            try:
                x = float(text)
            except ValueError:
                raise ValueError(f"{text!r} is not a number") from None
            if not 0.0 <= x <= MAX_NUMBER:
                raise ValueError(f"the number {x} is past {MAX_NUMBER}")
            return lambda w, out, x=x: np.full(len(w), x, np.float32)
        if kind == "name":
            if text in ("min", "max") and self.eat("("):
                args = [self.formula()]
                while self.eat(","):
                    args.append(self.formula())
                if not self.eat(")"):
                    raise ValueError(f"{text}( is not closed")
                reduce = np.minimum if text == "min" else np.maximum
                return lambda w, out, args=args, reduce=reduce: reduce.reduce([f(w, out) for f in args])
            if text in self.channels and text in self.made:
                raise ValueError(f"{text!r} is both a channel of the model and an ARKit channel")
            if text in self.channels:
                i = self.channels[text]
                return lambda w, out, i=i: w[:, i]
            if text in self.made:
                return lambda w, out, n=text: out[n]
            raise ValueError(f"{text!r} is not a channel of the model (nor an ARKit channel an earlier line made)")
        raise ValueError(f"{text!r} cannot start a term")


class RigMap:
    """A parsed map; `apply(weights [T, C])` gives {ARKit name: [T]} for every mapped channel."""

    def __init__(self, text: str, channels: list[str], origin: str = "map") -> None:
        index = {c: i for i, c in enumerate(channels)}
        self.lines: list[tuple[str, Formula]] = []
        made: dict[str, bool] = {}
        for n, raw in enumerate(text.splitlines(), 1):
            line = raw.split("#", 1)[0].strip()
            if not line:
                continue
            if "=" not in line:
                raise ValueError(f"{origin}:{n}: {line!r} is not `arkitName = formula`")
            name, expr = (p.strip() for p in line.split("=", 1))
            if name in made:
                raise ValueError(f"{origin}:{n}: {name} is mapped a second time")
            try:
                reader = _Reader(expr, index, made)
                formula = reader.formula()
                if reader.peek()[0] is not None:
                    raise ValueError(f"{reader.peek()[1]!r} where the formula should end")
            except ValueError as e:
                raise ValueError(f"{origin}:{n}: {name}: {e}") from None
            made[name] = True
            self.lines.append((name, formula))

    def apply(self, weights: np.ndarray) -> dict[str, np.ndarray]:
        w = np.asarray(weights, np.float32)
        out: dict[str, np.ndarray] = {}
        for name, formula in self.lines:
            v = np.asarray(formula(w, out), np.float32)
            out[name] = np.clip(np.nan_to_num(v, nan=0.0), 0.0, 1.0)
        return out


def load(path: Path | None, channels: list[str]) -> RigMap:
    """The map at `path` (the built-in one when None)."""
    path = BUILTIN if path is None else Path(path)
    return RigMap(path.read_text(), channels, str(path))


def for_model(folder: Path, channels: list[str]) -> RigMap:
    """The map a server uses for the model in `folder`: its own rigs/arkit52.map, else the built-in."""
    own = Path(folder) / "rigs" / "arkit52.map"
    return load(own if own.exists() else None, channels)


# The articulators a model's own map reads through a measured gain: each channel, the
# class of frames where it is high and the one where it is low (articulation.CLASSES).
FITTED = {"JawOpen": ("open", "bilabial"), "LipsTogether": ("bilabial", "open"),
          "LipsPucker": ("rounded", "open"), "LipsFunnel": ("rounded", "open")}


def fit_gains(pred: np.ndarray, teacher: np.ndarray, classes: np.ndarray, channels: list[str],
              groups: dict[str, tuple]) -> dict[str, tuple[float, float]]:
    """Per articulator, the gain a and offset b that carry the model's mean on its low and
    high classes of frames onto the teacher's (a x + b), gains within (0, MAX_NUMBER].
    `groups`: class name -> the visemes it holds. A channel whose contrast the model does
    not have (flat or reversed) keeps 1 and 0."""
    out = {}
    for name, (hi, lo) in FITTED.items():
        i = channels.index(name)
        sel_hi, sel_lo = np.isin(classes, groups[hi]), np.isin(classes, groups[lo])
        if not sel_hi.any() or not sel_lo.any():
            out[name] = (1.0, 0.0)
            continue
        m_hi, m_lo = pred[sel_hi, i].mean(), pred[sel_lo, i].mean()
        t_hi, t_lo = teacher[sel_hi, i].mean(), teacher[sel_lo, i].mean()
        if m_hi - m_lo <= 1e-3 or t_hi - t_lo <= 0:
            out[name] = (1.0, 0.0)
            continue
        a = float(min((t_hi - t_lo) / (m_hi - m_lo), MAX_NUMBER))
        out[name] = (round(a, 3), round(float(t_lo - a * m_lo), 3))
    return out


def with_gains(text: str, gains: dict[str, tuple[float, float]]) -> str:
    """`text` (a map) with every use of each fitted channel on a right-hand side read as
    a * channel + b, within [0, 1]."""
    def term(name):
        a, b = gains[name]
        if a == 1.0 and b == 0.0:
            return name
        sign = "-" if b < 0 else "+"
        scaled = f"{a:g} * {name} {sign} {abs(b):g}" if b != 0 else f"{a:g} * {name}"
        # kept to a channel's range, so products and ARKit's mouthClose <= jawOpen still hold
        return f"min(max({scaled}, 0), 1)"
    pattern = re.compile(r"\b(" + "|".join(map(re.escape, gains)) + r")\b")
    lines = []
    for raw in text.splitlines():
        code, hash_, comment = raw.partition("#")
        if "=" in code:
            left, right = code.split("=", 1)
            code = left + "=" + pattern.sub(lambda m: term(m.group(1)), right)
        lines.append(code + hash_ + comment)
    return "\n".join(lines) + "\n"
