"""The server crate's layers hold: every top-level module uses only modules of the layers
below its own, in the order ARCHITECTURE.md states, so no two modules lean on each other.
The order is read from ARCHITECTURE.md's `Layers, top to bottom:` line; a module the line
does not name, or a use that points up or sideways, fails."""

import re

from conftest import ROOT

SRC = ROOT / "server" / "src"


def layers():
    text = (ROOT / "ARCHITECTURE.md").read_text()
    m = re.search(r"^Layers, top to bottom \([^\n]*?\): (.+)$", text, re.M)
    assert m, "ARCHITECTURE.md has no 'Layers, top to bottom (...): ...' line"
    rank = {}
    levels = [lvl.strip() for lvl in m.group(1).rstrip(".").split("›")]
    for depth, level in enumerate(reversed(levels)):
        for name in re.findall(r"`([a-z_]+)`", level):
            rank[name] = depth
    return rank


def module_of(path):
    rel = path.relative_to(SRC)
    return rel.parts[0].removesuffix(".rs")


def uses():
    """{module: {module it uses}} from every `crate::NAME` path in its files, and the
    root's (`lib.rs`) under `lib`."""
    found = {}
    for path in SRC.rglob("*.rs"):
        mod = module_of(path)
        if mod in ("main", "bin"):
            continue  # binaries: they use the library from outside
        text = path.read_text()
        names = set(re.findall(r"\bcrate::([a-z_]+)", text))
        if mod == "lib":
            # The root's own functions (`crate::load_models`) are the root's.
            names = {n for n in names if (SRC / f"{n}.rs").exists() or (SRC / n).is_dir()}
        found.setdefault(mod, set()).update(n for n in names if n != mod)
    return found


def test_every_module_uses_only_the_layers_below_it():
    rank, graph = layers(), uses()
    unnamed = sorted(set(graph) - set(rank))
    assert not unnamed, f"modules ARCHITECTURE.md's layer line does not place: {unnamed}"
    wrong = []
    for mod, deps in sorted(graph.items()):
        for dep in sorted(deps):
            target = "lib" if dep not in rank and not (SRC / f"{dep}.rs").exists() and not (SRC / dep).is_dir() else dep
            if target not in rank:
                wrong.append(f"{mod} uses {dep}, which the layer line does not place")
            elif rank[target] >= rank[mod]:
                wrong.append(f"{mod} uses {target} (not below it)")
    assert not wrong, "\n".join(wrong)


def test_the_check_sees_a_use_that_points_up():
    rank = layers()
    assert rank["session"] > rank["engine"] > rank["model"], rank
    assert "engine" in uses()["session"]
