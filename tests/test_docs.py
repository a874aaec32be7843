"""The documentation holds together: every relative link and image of README.md, docs/*.md and
bench/*.md resolves (the file, and the heading of an anchor), the README stays short, its
results table is what the offline paper run computes (all but the solve times), the
laboratory's table is docs/compare.md's, and CI runs the README's test command."""
from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

from support.processes import REPO

README = REPO / "README.md"
README_MAX_LINES = 250
FENCE = re.compile(r"^(```|~~~).*?^\1", re.S | re.M)
INLINE_CODE = re.compile(r"`[^`\n]*`")
LINK = re.compile(r"!?\[[^\]\n]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
HTML_IMAGE = re.compile(r"<img\s[^>]*src=\"([^\"]+)\"", re.I)
HEADING = re.compile(r"^#{1,6}\s+(.*?)\s*#*\s*$", re.M)
EXTERNAL = re.compile(r"^[a-z][a-z0-9+.-]*:", re.I)


def documents() -> list[Path]:
    return [README, *sorted((REPO / "docs").glob("*.md")), *sorted((REPO / "bench").glob("*.md"))]


def prose(text: str) -> str:
    """The text without fenced code blocks and inline code (no links there)."""
    return INLINE_CODE.sub("", FENCE.sub("", text))


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, markup and punctuation dropped, spaces to '-'."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading).replace("`", "").lower()
    return re.sub(r"\s", "-", re.sub(r"[^\w\- ]", "", text))


def anchors(path: Path) -> set[str]:
    """Every heading anchor of a Markdown file (repeated headings get -1, -2, ... as on GitHub)."""
    seen: dict[str, int] = {}
    out = set()
    for heading in HEADING.findall(FENCE.sub("", path.read_text())):
        base = slug(heading)
        n = seen.get(base, 0)
        seen[base] = n + 1
        out.add(base if n == 0 else f"{base}-{n}")
    return out


def broken_links(path: Path) -> list[str]:
    """The relative links and images of ``path`` whose file or anchor does not exist."""
    text = prose(path.read_text())
    broken = []
    for target in LINK.findall(text) + HTML_IMAGE.findall(text):
        if EXTERNAL.match(target):
            continue
        name, _, anchor = target.partition("#")
        resolved = (path.parent / name).resolve() if name else path
        if not resolved.exists():
            broken.append(f"{target}: no file {resolved}")
        elif anchor and (resolved.suffix != ".md" or anchor not in anchors(resolved)):
            broken.append(f"{target}: no heading #{anchor} in {resolved.name}")
    return broken


@pytest.mark.parametrize("path", documents(), ids=lambda p: str(p.relative_to(REPO)))
def test_every_relative_link_and_image_resolves(path):
    assert broken_links(path) == []


def test_a_broken_link_is_found(tmp_path):
    (tmp_path / "there.md").write_text("# A heading\n\ntext\n")
    (tmp_path / "figure.png").write_bytes(b"\x89PNG\r\n\x1a\n")
    page = tmp_path / "page.md"
    page.write_text("[ok](there.md) [ok](there.md#a-heading) ![ok](figure.png) [ok](https://example.org/x.md)\n"
                    "`[in code](missing.md)`\n```\n[in a block](missing.md)\n```\n"
                    "[file](missing.md) [anchor](there.md#no-such-heading) ![image](missing.png)\n")
    assert [b.split(":")[0] for b in broken_links(page)] == [
        "missing.md", "there.md#no-such-heading", "missing.png"]


def test_the_documents_are_found():
    names = {str(p.relative_to(REPO)) for p in documents()}
    assert {"README.md", "docs/nodes.md", "docs/ros2.md", "bench/README.md"} <= names


def test_readme_is_short():
    assert len(README.read_text().splitlines()) <= README_MAX_LINES


def markdown_rows(text: str, header: str) -> dict[str, list[str]]:
    """The rows of the Markdown table that starts with the line ``header``: first cell -> the others."""
    lines = text.splitlines()
    start = lines.index(header) + 2
    rows = {}
    for line in lines[start:]:
        if not line.startswith("|"):
            break
        cells = [c.strip() for c in line.strip("|").split("|")]
        rows[cells[0]] = cells[1:]
    return rows


def test_readme_results_table_is_what_the_paper_run_computes(offline_paper):
    """All but the solve times: those depend on the machine."""
    from tank_bringup_scripts.metrics import compute_metrics, metrics_table
    from tank_mpc.settings import load_mpc_settings
    from tank_plant.model import load_tank_parameters

    params, settings = load_tank_parameters(), load_mpc_settings()
    table = metrics_table({m: compute_metrics(r.t, r.reference, r.level, r.inlet_flow, r.solve_time, params,
                                              settings, r.initial_flow) for m, r in offline_paper.items()})
    header = table.splitlines()[0]
    expected = {k: v for k, v in markdown_rows(table, header).items() if "solve time" not in k}
    readme = markdown_rows(README.read_text(), header)
    assert {k: v for k, v in readme.items() if "solve time" not in k} == expected
    assert set(readme) == set(markdown_rows(table, header))


def test_laboratory_table_is_compare_md():
    """docs/laboratory.md's IAE and lowest levels are those of docs/compare.md, scenario by scenario."""
    compare = (REPO / "docs" / "compare.md").read_text()
    laboratory = markdown_rows((REPO / "docs" / "laboratory.md").read_text(),
                               "| scenario | IAE NMPC | IAE LMPC | IAE LTV "
                               "| lowest level after the step down NMPC / LMPC / LTV [m] |")
    assert laboratory
    for scenario, cells in laboratory.items():
        section = compare[compare.index(f"## {scenario}:"):]
        rows = markdown_rows(section, "| metric | NMPC | LMPC | LTV |")
        assert cells[:3] == rows["IAE [m s]"], scenario
        assert cells[3] == " / ".join(rows["lowest level after step down [m]"]), scenario


def test_ci_runs_the_readme_test_command():
    block = FENCE.search(README.read_text()).group(0).splitlines()[1:-1]
    commands = [shlex.split(line, comments=True) for line in block]
    assert commands == [["make", "run"], ["make", "test"]]
    ci = [shlex.split(line, comments=True) for line in (REPO / ".ci" / "run").read_text().splitlines()]
    assert ci[-1] == ["make", "test"]
