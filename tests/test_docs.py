"""The documentation stays in step with itself and with the code.

- Every relative link and every ``#anchor`` in README.md, CONTRIBUTING.md and docs/*.md resolves:
  the file exists, and the anchor is a heading of the target under GitHub's slug rules (or an
  explicit ``<a id>``). The checker has tests of its own on synthetic pages, so it can fail.
- Every ``docs/...md`` that a code comment cites exists, and a quoted section name after it is a
  heading there; nothing cites the design notes that are not in the repository.
- docs/config.md names every key of every section of ``soc_cli/config.py`` (under that section).
- The template plugin and its config run through the CLI, and the closed loop beats the open loop.
"""

from __future__ import annotations

import json
import re
import typing
from pathlib import Path

import pytest
import yaml
from pydantic import BaseModel

from soc_cli import build_model, load_config
from soc_cli.config import Config
from tests.clirun import invoke, stderr_of, write_yaml

ROOT = Path(__file__).resolve().parents[1]
PAGES = sorted([ROOT / "README.md", ROOT / "CONTRIBUTING.md", *(ROOT / "docs").glob("*.md")])

_FENCE = re.compile(r"^\s*(```|~~~)")
_HEADING = re.compile(r"^(#{1,6})\s+(.*?)\s*#*\s*$")
_LINK = re.compile(r"(?<!!)\[(?:[^\[\]]|\[[^\]]*\])*\]\(([^()\s]+)(?:\s+\"[^\"]*\")?\)")
_IMAGE = re.compile(r"!\[[^\]]*\]\(([^()\s]+)\)")
_EXPLICIT = re.compile(r"<a\s+(?:id|name)=\"([^\"]+)\"")
_CODE_SPAN = re.compile(r"(`+)(.+?)\1")


# --- the checker --------------------------------------------------------------------------

def slug(text: str) -> str:
    """GitHub's anchor for a heading: markup dropped, lowercase, punctuation other than ``-`` and
    ``_`` removed, each space a ``-``."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", text)      # [text](url) -> text
    text = re.sub(r"<[^>]+>", "", text)                           # inline HTML
    text = text.replace("`", "").replace("*", "")
    text = text.strip().lower()
    text = re.sub(r"[^\w\- ]", "", text)                          # \w keeps letters, digits and _
    return text.replace(" ", "-")


def _prose_lines(text: str):
    """``(line number, line)`` outside fenced code blocks."""
    fenced = False
    for number, line in enumerate(text.splitlines(), 1):
        if _FENCE.match(line):
            fenced = not fenced
            continue
        if not fenced:
            yield number, line


def anchors(text: str) -> set[str]:
    """The anchors of a page: its headings' slugs (duplicates numbered -1, -2, ...), explicit ids."""
    found: set[str] = set()
    seen: dict[str, int] = {}
    for _, line in _prose_lines(text):
        m = _HEADING.match(line)
        if m:
            base = slug(m.group(2))
            n = seen.get(base, 0)
            seen[base] = n + 1
            found.add(base if n == 0 else f"{base}-{n}")
        found.update(_EXPLICIT.findall(line))
    return found


def links(text: str):
    """``(line number, target)`` of the Markdown links and images outside code."""
    for number, line in _prose_lines(text):
        line = _CODE_SPAN.sub("", line)
        for m in _LINK.finditer(line):
            yield number, m.group(1)
        for m in _IMAGE.finditer(line):
            yield number, m.group(1)


def broken_links(page: Path) -> list[str]:
    """What is wrong with the relative links of ``page``: one message per broken link."""
    problems = []
    cache: dict[Path, set[str]] = {}

    def anchors_of(path: Path) -> set[str]:
        if path not in cache:
            cache[path] = anchors(path.read_text(encoding="utf-8"))
        return cache[path]

    for number, target in links(page.read_text(encoding="utf-8")):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target):              # http:, https:, mailto:
            continue
        path_part, _, anchor = target.partition("#")
        dest = page if not path_part else (page.parent / path_part).resolve()
        where = f"{page.name}:{number}: {target}"
        if not dest.exists():
            problems.append(f"{where}: no such file {dest}")
            continue
        if anchor:
            if dest.is_dir() or dest.suffix != ".md":
                problems.append(f"{where}: an anchor into a file that is not a Markdown page")
            elif anchor not in anchors_of(dest):
                problems.append(f"{where}: no heading with anchor #{anchor} in {dest.name}")
    return problems


# --- the checker can fail ------------------------------------------------------------------

@pytest.mark.parametrize("heading, expected", [
    ("Conventions of the linear stages", "conventions-of-the-linear-stages"),
    ("summary.json", "summaryjson"),
    ("`cost`", "cost"),
    ("LQR (eqs. (r_1), (r_2))", "lqr-eqs-r_1-r_2"),
    ("Parsing the HELLO params in C or C++", "parsing-the-hello-params-in-c-or-c"),
    ("Experiment length (`identify.max_lag`)", "experiment-length-identifymax_lag"),
    ("1. Run the template", "1-run-the-template"),
    ("Executors: more cores, more machines", "executors-more-cores-more-machines"),
    ("A [linked](other.md) heading", "a-linked-heading"),
])
def test_slugs_follow_githubs_rules(heading, expected):
    assert slug(heading) == expected


def test_the_checker_finds_broken_links_and_anchors(tmp_path):
    (tmp_path / "other.md").write_text("# Other\n\n## Same\n\n## Same\n\n<a id=\"eq-1\"></a>\n")
    page = tmp_path / "page.md"
    page.write_text(
        "# Page\n\n## Here\n\n"
        "[ok](other.md) [ok](other.md#same) [ok](other.md#same-1) [ok](other.md#eq-1) [ok](#here)\n"
        "[ok](https://example.org/missing.md#nowhere) `[not a link](missing.md)`\n"
        "```\n[in a code block](missing.md)\n```\n"
        "[bad file](missing.md) [bad anchor](other.md#same-2) [bad local](#there)\n"
        "![bad image](figures/none.png)\n"
    )
    problems = broken_links(page)
    assert len(problems) == 4, problems
    assert "missing.md" in problems[0] and "no such file" in problems[0]
    assert "#same-2" in problems[1] and "#there" in problems[2] and "none.png" in problems[3]


def test_the_pages_exist():
    names = {p.name for p in PAGES}
    assert {"README.md", "CONTRIBUTING.md", "index.md", "design.md", "your-simulator.md", "config.md",
            "cli.md", "models.md", "controllers.md", "executors.md", "artifacts.md", "python-api.md"} <= names


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_and_anchor_resolves(page):
    assert not broken_links(page)


def test_the_readme_keeps_the_quick_start():
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    assert "make test" in text and "make run" in text
    index = (ROOT / "docs" / "index.md").read_text(encoding="utf-8")
    listed = {target.partition("#")[0] for _, target in links(index)}
    missing = [p.name for p in (ROOT / "docs").glob("*.md") if p.name != "index.md" and p.name not in listed]
    assert not missing, f"docs/index.md does not list {missing}"


# --- the code cites what is in the repository ----------------------------------------------

_SOURCES = [*(ROOT / "soc_cli").rglob("*.py"), *(ROOT / "tests").rglob("*.py"), *(ROOT / "bench").rglob("*.py"),
            *(ROOT / "examples").rglob("*.py"), *(ROOT / "examples").rglob("*.c"), *(ROOT / "configs").glob("*.yaml"),
            ROOT / "Makefile"]
_CITATION = re.compile(r"(docs/[\w-]+\.md|CONTRIBUTING\.md)(?:[,:]?\s+\"([^\"]+)\")?")


def test_code_cites_only_pages_and_sections_that_exist():
    problems = []
    for source in _SOURCES:
        if source == Path(__file__):
            continue
        text = source.read_text(encoding="utf-8")
        # the two contract files kept outside the repository (spelt in parts, so that this test
        # itself is no citation of them)
        for name in ("DESIGN" + ".md", "STYLE" + ".md"):
            if name in text:
                problems.append(f"{source.relative_to(ROOT)} cites {name}, which is not in the repository")
        for m in _CITATION.finditer(text):
            page = ROOT / m.group(1)
            if not page.exists():
                problems.append(f"{source.relative_to(ROOT)} cites {m.group(1)}, which does not exist")
            elif m.group(2) and slug(m.group(2)) not in anchors(page.read_text(encoding="utf-8")):
                problems.append(f"{source.relative_to(ROOT)} cites {m.group(1)} \"{m.group(2)}\": no such heading")
    assert not problems, "\n".join(problems)


# --- the config reference names every key -------------------------------------------------

def _section_type(annotation) -> type[BaseModel] | None:
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    inner = [a for a in typing.get_args(annotation) if isinstance(a, type) and issubclass(a, BaseModel)]
    return inner[0] if len(inner) == 1 else None


def _keys(model: type[BaseModel], prefix: str = ""):
    """Every dotted key below ``model``, nested sections included (``evaluate.mpc.horizon``)."""
    for name, field in model.model_fields.items():
        yield prefix + name
        sub = _section_type(field.annotation)
        if sub is not None:
            yield from _keys(sub, f"{prefix}{name}.")


def _config_sections() -> dict[str, str]:
    """docs/config.md cut at its ``## `section``` headings: section -> its text."""
    text = (ROOT / "docs" / "config.md").read_text(encoding="utf-8")
    parts = re.split(r"^## `([a-z_]+)`\s*$", text, flags=re.M)
    return dict(zip(parts[1::2], parts[2::2]))


def test_the_config_reference_names_every_key():
    sections = _config_sections()
    missing = []
    for section, field in Config.model_fields.items():
        if section not in sections:
            missing.append(f"{section} (no '## `{section}`' heading)")
            continue
        text = sections[section]
        for key in _keys(_section_type(field.annotation)):
            leaf = key.rsplit(".", 1)[-1]
            if not re.search(rf"(?<![\w.]){re.escape(leaf)}(?=[:`])", text):
                missing.append(f"{section}.{key}")
    assert not missing, f"docs/config.md does not document: {', '.join(missing)}"


def test_the_key_check_can_fail():
    sections = _config_sections()
    assert "mpc:" in sections["evaluate"]                           # a nested section is found
    assert not re.search(r"(?<![\w.])no_such_key(?=[:`])", sections["evaluate"])
    assert set(sections) == set(Config.model_fields)


# --- the template runs first time -----------------------------------------------------------

def test_the_template_plugin_runs_and_the_closed_loop_beats_the_open_loop(tmp_path):
    """configs/template_plugin.yaml through the stages of ``soc run``; a copy with fewer runs and
    no figures (the factory made absolute, the rest as shipped) keeps it to a few seconds."""
    shipped = ROOT / "configs" / "template_plugin.yaml"
    model = build_model(load_config(shipped).model, base_dir=shipped.parent)   # the relative factory resolves
    assert (model.n_x, model.n_u, model.n_y) == (50, 2, 3)
    data = yaml.safe_load(shipped.read_text())
    data["model"]["factory"] = f"{ROOT / 'examples' / 'template_plugin.py'}:make_model"
    data["evaluate"].update(runs=200, figures=False)
    config = write_yaml(tmp_path / "template.yaml", data)
    run_dir = tmp_path / "run"
    result = invoke("run", "--config", config, "--run-dir", run_dir, "--quiet")
    assert result.exit_code == 0, stderr_of(result)
    summary = json.loads((run_dir / "summary.json").read_text())
    closed, opened = summary["controllers"]["closed_loop"], summary["controllers"]["open_loop"]
    assert summary["rom"]["markov_rel_error"] < 1e-3
    assert closed["in_band_fraction"] > 0.85 and opened["in_band_fraction"] < 0.75
    assert closed["expected_cost"] < opened["expected_cost"]
    assert closed["rms_error"] < 0.7 * opened["rms_error"]
    oracle = summary["controllers"]["oracle"]
    assert closed["expected_cost"] < 1.02 * oracle["expected_cost"]
