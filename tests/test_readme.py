"""The README's numbers are the ones in the result files it cites, its links resolve, and it stays
a front page; docs/usage.md and `make help` name every target and variable of the Makefile.

A number in the README carries its source right after it, as an HTML comment that renders as
nothing: `<!-- source: docs/results/FILE.json#key.path -->` (a list index or a row selector as
`rows[bench=policy]`). A table is preceded by `<!-- source: FILE.json -->`; its rows are the
file's `table` entries by name. `NOT MEASURED` in place of a number means the file holds null
there: fill in both at once."""

from __future__ import annotations

import json
import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
SOURCE = re.compile(r"<!-- source: (?P<path>[^#\s]+)(?:#(?P<key>\S+))? -->")
TABLE1_ROWS = ("dp", "act", "cfgdp, the paper's schedule", "cfgdp, the schedule chosen on the selection set",
               "cfgdp-nocfg", "cfgdp-nostep")


def _readme() -> str:
    return README.read_text()


def _resolve(obj, key: str):
    for part in key.split("."):
        m = re.fullmatch(r"(\w+)\[(\w+)=([\w-]+)\]", part)
        if m:
            (obj,) = [r for r in obj[m.group(1)] if str(r.get(m.group(2))) == m.group(3)]
        else:
            obj = obj[int(part)] if isinstance(obj, list) else obj[part]
    return obj


def _duration(s: float) -> str:
    s = round(s)
    h, m, sec = s // 3600, s % 3600 // 60, s % 60
    if h:
        return f"{h} h {m} min" + (f" {sec} s" if sec else "")
    return f"{m} min {sec} s"


def _formatted(key: str, value) -> str:
    """How the README prints a value of this kind of key."""
    if isinstance(value, list):
        return " - ".join(_formatted(key, v) for v in (min(value), max(value)))
    last = key.split(".")[-1]
    if last == "wall_s":
        return _duration(value)
    if last == "estimate_s":
        return "~" + _duration(round(value / 60) * 60)
    if last == "p50_ms":
        return f"{value:.2f} ms p50"
    if last in ("value", "lo", "hi"):
        return f"{100 * value:.1f} %"
    raise AssertionError(f"README cites {key}: no format for this kind of number in tests/test_readme.py")


def _success(cell: dict) -> str:
    return f"{100 * cell['value']:.1f} % [{100 * cell['lo']:.1f}, {100 * cell['hi']:.1f}]"


def _cited_tables(text: str):
    """(path, [rows as lists of cells]) for each table right after a file-level source comment."""
    lines = text.splitlines()
    for i, line in enumerate(lines):
        m = SOURCE.fullmatch(line.strip())
        if m and not m.group("key"):
            rows = []
            for row in lines[i + 1:]:
                if not row.startswith("|"):
                    break
                rows.append([c.strip() for c in row.strip().strip("|").split("|")])
            yield m.group("path"), rows[2:]  # header and separator


def test_readme_is_a_front_page():
    lines = _readme().splitlines()
    assert len(lines) <= 150, f"README.md has {len(lines)} lines (at most 150: move details into docs/)"
    long = [i + 1 for i, line in enumerate(lines) if len(line) > 200]
    assert not long, f"README.md lines over 200 characters: {long}"


def test_table_one_is_the_json_it_cites():
    tables = list(_cited_tables(_readme()))
    assert tables, "README.md: no table with a source comment"
    seen = set()
    for path, rows in tables:
        data = json.loads((ROOT / path).read_text())
        assert rows, f"{path}: the cited table has no rows"
        for cells in rows:
            name = cells[0]
            assert name in data["table"], f"README row {name!r} is not a row of {path}"
            assert cells[-1] == _success(data["table"][name]["success_rate"]), f"README row {name!r} vs {path}"
            seen.add(name)
    assert set(TABLE1_ROWS) <= seen


def test_every_cited_number_is_the_one_in_its_file():
    cited = 0
    for line in _readme().splitlines():
        for m in SOURCE.finditer(line):
            path, key = m.group("path"), m.group("key")
            assert (ROOT / path).is_file(), f"README cites {path}: no such file"
            if not key:
                continue
            value = _resolve(json.loads((ROOT / path).read_text()), key)
            before = line[: m.start()].replace("*", "").rstrip(" :")
            if before.endswith("NOT MEASURED"):
                assert value is None, f"README says NOT MEASURED but {path}#{key} is {value!r}: fill in the README"
                continue
            assert value is not None, f"{path}#{key} is null: the README prints a number for it"
            expected = _formatted(key, value)
            assert before.endswith(expected), f"README: {before[-40:]!r} should end with {expected!r} ({path}#{key})"
            cited += 1
    assert cited >= 3


def test_each_number_is_cited_once():
    keys = [m.group(0) for m in SOURCE.finditer(_readme())]
    assert len(keys) == len(set(keys)), "README cites one number twice"


def test_the_prose_agrees_with_table_one():
    text = _readme()
    m = re.search(r"K\^K / \(K\+1\)\^\(K\+1\) = ([\d.]+) % at K = (\d+)", text)
    assert m, "README: the memoryless ceiling is not stated"
    k = int(m.group(2))
    ceiling = k**k / (k + 1) ** (k + 1)
    assert m.group(1) == f"{100 * ceiling:.1f}"
    path = next(p for p, _ in _cited_tables(text) if "table1" in p)
    t = {name: row["success_rate"] for name, row in json.loads((ROOT / path).read_text())["table"].items()}
    assert t["dp"]["lo"] <= ceiling <= t["dp"]["hi"], "DP 'sits at the ceiling'"
    assert t["cfgdp, the paper's schedule"]["value"] < t["dp"]["value"], "the paper's schedule 'scores below DP'"
    chosen, nocfg = t["cfgdp, the schedule chosen on the selection set"], t["cfgdp-nocfg"]
    assert chosen["lo"] <= nocfg["hi"] and nocfg["lo"] <= chosen["hi"], "guidance 'adds nothing measurable'"


def _slug(heading: str) -> str:
    """GitHub's anchor of a markdown heading."""
    s = re.sub(r"[^\w\- ]", "", heading.strip().lower().replace("`", ""))
    return s.replace(" ", "-")


@pytest.mark.parametrize("doc", ["README.md", "docs/usage.md", "docs/results.md"])
def test_relative_links_resolve(doc):
    path = ROOT / doc
    text = re.sub(r"```.*?```", "", path.read_text(), flags=re.S)
    links = re.findall(r"\]\(([^)\s]+)\)", text)
    assert links or doc != "README.md"
    for link in links:
        if re.match(r"[a-z]+:", link):
            continue
        target, _, anchor = link.partition("#")
        file = (path.parent / target).resolve() if target else path
        assert file.exists(), f"{doc}: link {link} -> {file} does not exist"
        if anchor and file.suffix == ".md":
            headings = [_slug(h) for h in re.findall(r"^#+ (.+)$", file.read_text(), flags=re.M)]
            assert anchor in headings, f"{doc}: link {link}: no heading {anchor!r} in {target or doc}"


def _makefile():
    text = (ROOT / "Makefile").read_text()
    phony = re.search(r"^\.PHONY: (.+)$", text, flags=re.M).group(1).split()
    variables = re.findall(r"^([A-Z_]+) \?=", text, flags=re.M)
    return phony, variables


def test_usage_and_make_help_name_every_target_and_variable():
    phony, variables = _makefile()
    usage = (ROOT / "docs" / "usage.md").read_text()
    documented = set(re.findall(r"^\| `make ([a-z-]+)`", usage, flags=re.M))
    documented |= set(re.findall(r"^\| `make [a-z-]+` / `make ([a-z-]+)`", usage, flags=re.M))
    assert documented == set(phony), f"docs/usage.md's targets vs the Makefile: {documented ^ set(phony)}"
    for v in variables:
        assert f"`{v}=" in usage or f"`{v}`" in usage, f"docs/usage.md does not describe the variable {v}"
    out = subprocess.run(["make", "-s", "-C", str(ROOT), "help"], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    listed = set(re.findall(r"[a-z][a-z-]+", out.stdout.split("(")[0])) - {"make"}
    assert listed == set(phony) - {"help"}, f"make help vs the Makefile's targets: {listed ^ (set(phony) - {'help'})}"
    table = _readme().split("The make targets", 1)[1].split("\n\n## ", 1)[0]  # the README's target table
    in_readme = set(re.findall(r"`([a-z][a-z-]+)`", table))
    assert set(phony) <= in_readme, f"README's make targets lack {set(phony) - in_readme}"
