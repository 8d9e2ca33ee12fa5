"""The README against the code, mechanically: every metric the server describes is in the
README's metric list, and every flag of `facestream-server serve` is in the README's flag
table with the default `--help` gives (and no row names a flag the server lacks)."""

import re
import subprocess

from conftest import BIN, ROOT

# README defaults that describe what the server computes rather than a literal value.
DESCRIBED = {
    "--workers": "one per core",
    "--models": "the repository's models/",
    "--allowed-origins": "any",
    "--metrics-addr": "— (on the HTTP address)",
    "--default-model": "default",
}


def metric_names():
    text = (ROOT / "server" / "src" / "metrics.rs").read_text()
    return re.findall(r'pub const [A-Z_]+: &str = "(facestream_[a-z_]+)";', text)


def test_every_metric_is_in_the_readme():
    readme = (ROOT / "README.md").read_text()
    names = metric_names()
    assert len(names) > 10, names
    missing = [n for n in names if f"`{n}" not in readme]
    assert not missing, f"metrics the README does not list: {missing}"


def help_defaults():
    """{flag: default or None} from `facestream-server serve --help`."""
    out = subprocess.run([str(BIN), "serve", "--help"], capture_output=True, text=True, check=True).stdout
    flags = {}
    # One entry per option: its line starts with the flag, its text runs until the next.
    for entry in re.split(r"\n(?=\s*(?:-\w, )?--[a-z0-9-]+)", out):
        m = re.match(r"\s*(?:-\w, )?(--[a-z0-9-]+)", entry)
        if not m or m.group(1) in ("--help", "--version"):
            continue
        d = re.search(r"\[default: ([^\]]*)\]", entry)
        flags[m.group(1)] = d.group(1) if d else None
    return flags


def readme_rows():
    """{flag: README default} from the flag table's rows."""
    rows = {}
    for line in (ROOT / "README.md").read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) < 3 or not cells[0].startswith("`--"):
            continue
        names = re.findall(r"`(--[a-z0-9-]+)", cells[0])
        defaults = [d.strip().replace("`", "") for d in cells[1].split(",")]
        if len(defaults) != len(names):
            defaults = [cells[1].replace("`", "")] * len(names)
        rows.update(zip(names, defaults))
    return rows


def same(readme, help_value):
    if help_value is None:
        return readme == "—" or readme.startswith("— ")
    try:
        return float(readme) == float(help_value)
    except ValueError:
        return readme == help_value


def test_the_readme_flag_table_matches_help():
    flags, rows = help_defaults(), readme_rows()
    assert len(flags) > 20, flags
    unknown = sorted(set(rows) - set(flags))
    assert not unknown, f"README rows for flags the server does not have: {unknown}"
    missing = sorted(set(flags) - set(rows))
    assert not missing, f"flags the README table does not list: {missing}"
    wrong = {f: (rows[f], flags[f]) for f in flags
             if f not in DESCRIBED and not same(rows[f], flags[f])}
    assert not wrong, f"README default vs --help (flag: (readme, help)): {wrong}"
    for f, text in DESCRIBED.items():
        assert rows[f] == text, (f, rows[f])
