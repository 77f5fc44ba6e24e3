"""docs/model.md has a heading for every modelling-decision label the repository cites (pure Python, no JAX).

Labels: S-n and S-n.m (modelling and numerical decisions), A-n.m, and the bare A1 ... A99 readings of the printed
example.  They are collected from the Python, Markdown and notebook (cell sources only) files of the package, the
scripts, the notebooks, the docs, the tests and README.md.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MODEL = ROOT / "docs" / "model.md"
SOURCES = ("jaxdsc", "tuning", "benchmarks", "notebooks", "docs", "tests", "README.md")
SUFFIXES = (".py", ".md", ".ipynb")
EXCLUDED = {MODEL.resolve(), Path(__file__).resolve()}

# S-7, S-7.1, A-4.0, A12; "S-7" inside "S-7.1" is not a separate citation, GPU names such as "NVIDIA A10" are not labels
LABEL = re.compile(r"(?<!NVIDIA )(?<!nvidia-)\b(?:[SA]-\d+(?:\.\d+)?|A\d{1,2})(?!\w|\.\d)")
# a file name as the page would cite it, and an absolute path (not the // of a URL)
FILE_NAME = re.compile(r"[A-Za-z0-9_/.-]+\.(?:md|py|ipynb|txt|json|tsv|csv)\b")
ABSOLUTE_PATH = re.compile(r"(?<![\w.~/:])/[A-Za-z_][\w.-]*/")


def _text(path: Path) -> str:
    if path.suffix == ".ipynb":  # cell sources only: outputs may hold base64 images
        cells = json.loads(path.read_text(encoding="utf-8")).get("cells", [])
        return "\n".join("".join(c.get("source", [])) for c in cells)
    return path.read_text(encoding="utf-8")


def _files() -> list[Path]:
    out = []
    for name in SOURCES:
        p = ROOT / name
        if p.is_file():
            out.append(p)
        elif p.is_dir():
            out += sorted(f for f in p.rglob("*") if f.is_file() and f.suffix in SUFFIXES)
    return [f for f in out if f.resolve() not in EXCLUDED and ".ipynb_checkpoints" not in f.parts]


def cited_labels() -> dict[str, list[str]]:
    """label -> the files (relative paths) that cite it."""
    cited: dict[str, list[str]] = {}
    for f in _files():
        for label in sorted(set(LABEL.findall(_text(f)))):
            cited.setdefault(label, []).append(str(f.relative_to(ROOT)))
    return cited


def _headings(text: str) -> list[str]:
    """Markdown heading lines (starting with '#'), outside fenced code blocks."""
    out, fence = [], False
    for line in text.splitlines():
        if line.lstrip().startswith(("```", "~~~")):
            fence = not fence
        elif not fence and line.startswith("#"):
            out.append(line)
    return out


def _has_token(line: str, label: str) -> bool:
    return re.search(rf"(?<![\w.-]){re.escape(label)}(?!\w|\.\d)", line) is not None


def _model() -> str:
    return MODEL.read_text(encoding="utf-8")


def test_collector_finds_the_known_citations() -> None:
    cited = cited_labels()
    for label in ("S-2", "S-7", "S-7.4", "S-8", "S-9", "S-13.6", "A5", "A14"):
        assert label in cited, label
    assert "S-7" not in LABEL.findall("see S-7.1 and S-7.2"), "S-7.1 must not count as a citation of S-7"
    assert LABEL.findall("(S-7.1-S-7.3, A1)") == ["S-7.1", "S-7.3", "A1"]
    assert LABEL.findall("an NVIDIA A10 card, A100, 0xA12") == []


def test_every_cited_label_has_a_heading() -> None:
    heads = _headings(_model())
    missing = {label: files for label, files in cited_labels().items()
               if not any(_has_token(h, label) for h in heads)}
    assert not missing, f"labels cited without a heading in docs/model.md: {missing}"


def test_heading_match_is_whole_token() -> None:
    assert not _has_token("### S-7.1 · Plant", "S-7")
    assert _has_token("## S-7 · The simulation example", "S-7")
    assert not _has_token("### A12 · P", "A1")


def test_contents_lists_every_heading_label() -> None:
    text = _model()
    contents = text.split("## Contents", 1)[1].split("\n## ", 1)[0]
    for head in _headings(text):
        m = LABEL.match(head.lstrip("#").strip())
        if m:
            assert _has_token(contents, m.group(0)), f"{m.group(0)} is missing from the contents table"


def _in_repository(name: str) -> bool:
    """A file name the page cites is a file of the repository: relative to docs/ (a link), to the root,
    or to the package (``controller.py``)."""
    if any((base / name).is_file() for base in (MODEL.parent, ROOT, ROOT / "jaxdsc")):
        return True
    return "/" not in name and any(ROOT.glob(f"*/{name}"))


def test_no_references_outside_the_repository() -> None:
    text = _model()
    names = set(FILE_NAME.findall(text))
    assert "controller.py" in names and "numerics.md" in names  # the collector sees the page's citations
    outside = sorted(n for n in names if not _in_repository(n))
    assert not outside, f"docs/model.md cites files the repository does not hold: {outside}"
    assert not ABSOLUTE_PATH.search(text), f"docs/model.md names a machine path: {ABSOLUTE_PATH.search(text)}"
    assert _in_repository("sim.py") and not _in_repository("NOTES.md") and ABSOLUTE_PATH.search("see /a/b")
