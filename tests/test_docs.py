"""The repository speaks of what is: no history wording, and citations that resolve.

History wording is what a lab notebook leaves behind: numbered rounds or sessions of work,
"an earlier version", commit hashes used as places where an old table lives. The patterns
below are the ones the README used as a lab notebook; a hit fails with ``file:line``.
"""
from __future__ import annotations

import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SCOPE = ("README.md", "docs", "pipeline", "model", "tasks", "dag", "tests", "bench", "configs", "luigi.cfg")
TEXT_SUFFIXES = {".py", ".md", ".cfg", ".txt", ".toml", ".csv", ".json", ".yaml", ".yml", ".ini", ".sh"}
SELF = Path(__file__).resolve()

# (pattern, what it catches); case-insensitive
HISTORY = [
    (r"\bsessions?[ -]\d", "numbered session ('session 6', 'sessions 1-4', 'session-5')"),
    (r"\bthis session\b", "'this session'"),
    (r"\brounds?[ -]\d", "numbered round ('round 3')"),
    (r"\bround of work\b", "'round of work'"),
    (r"\b(?:earlier|previous|prior|older) (?:version|run|reading|session|round|commit|tree|table|"
     r"implementation|pipeline|attempt|code)s?\b", "an earlier version / run / reading"),
    (r"\bour earlier\b", "'our earlier ...'"),
    (r"\bpreviously\b", "'previously'"),
    (r"\bsuperseded\b", "'superseded'"),
    (r"\bwhat changed in\b", "'what changed in ...'"),
    # a commit hash as a location: "at commit c79bdd7", "(commit 974ffdc)", "in this README at 352f09a"
    (r"\b(?:commits?|at|see|in) (?=[0-9a-f]*\d)(?=[0-9a-f]*[a-f])[0-9a-f]{7,40}\b", "a commit hash as a location"),
]
HISTORY_RX = re.compile("|".join(f"(?:{p})" for p, _ in HISTORY), re.IGNORECASE)



def _files() -> list[Path]:
    out = []
    for name in SCOPE:
        p = REPO / name
        if p.is_file():
            out.append(p)
        elif p.is_dir():
            out += [f for f in sorted(p.rglob("*")) if f.is_file() and f.suffix in TEXT_SUFFIXES
                    and "__pycache__" not in f.parts and f.resolve() != SELF]
    return out


def _hits(rx: re.Pattern, files: list[Path]) -> list[str]:
    hits = []
    for f in files:
        try:
            lines = f.read_text(encoding="utf-8").splitlines()
        except UnicodeDecodeError:
            continue
        for i, line in enumerate(lines, 1):
            m = rx.search(line)
            if m:
                hits.append(f"{f.relative_to(REPO)}:{i}: {m.group(0)!r}: {line.strip()[:120]}")
    return hits


@pytest.mark.parametrize("text", [
    "Session 6 took the tree of session 4's fresh run",
    "Sessions 1-4 took the values from h^v",
    "Session-5 variants of the paper decoder",
    "measured in round 3 of the work",
    "An earlier run's detector (P 0.62 / R 0.41)",
    "the paper decoder (our earlier reading)",
    "their tables are in this README at commit 352f09a",
    "the session-4 tree (commit 974ffdc)",
    "What changed in the decoder",
])
def test_history_patterns_catch_notebook_wording(text):
    assert HISTORY_RX.search(text), text


@pytest.mark.parametrize("text", [
    "relative to the previous edge's heading",
    "an n-gram that already occurred earlier in the continuation",
    "the previous complete artifact is left untouched",
    "commit the transaction, then rename",
    "floats rounded to 3 decimals",
    "scan 17DRP5sb8fy, viewpoint 0b22fa63d0f54a529c525afbf2e8bb25",
])
def test_history_patterns_leave_ordinary_words_alone(text):
    assert not HISTORY_RX.search(text), text


def test_no_history_wording():
    hits = _hits(HISTORY_RX, _files())
    assert not hits, "history wording (describe what is, not when it changed):\n" + "\n".join(hits)



# ----------------------------------------------------------------------------- citations

def _rel(f: Path) -> str:
    return str(f.relative_to(REPO)) if f.is_relative_to(REPO) else str(f)


def _headings(md: Path) -> set[str]:
    return {m.group(1).strip().lower() for m in re.finditer(r"^#+\s+(.+?)\s*$", md.read_text(), re.M)}


CITE_RX = re.compile(r"(README|docs/DESIGN\.md|docs/DECISIONS\.md|DESIGN\.md|DECISIONS\.md)\s*,?\s*\"([^\"]+)\"")
# a measurement cited from the README ("(measured, README)", "(seed 0; README)"): the README holds
# no measurements; what was measured and chosen is in docs/DECISIONS.md
README_MEASURED_RX = re.compile(r"\bmeasured\b.*\bREADME\b(?!\.md)|[;,(]\s*README\)")


def _citation_hits(files: list[Path]) -> list[str]:
    """``README "Section"`` / ``docs/DECISIONS.md "Section"`` whose section heading does not exist,
    and measurements cited from the README."""
    docs = {"README": REPO / "README.md", "DESIGN.md": REPO / "docs" / "DESIGN.md",
            "DECISIONS.md": REPO / "docs" / "DECISIONS.md"}
    heads = {k: _headings(p) if p.exists() else set() for k, p in docs.items()}
    bad = []
    for f in files:
        if f.suffix not in {".py", ".cfg"} and f.name != "luigi.cfg":
            continue
        for i, line in enumerate(f.read_text(encoding="utf-8").splitlines(), 1):
            if README_MEASURED_RX.search(line):
                bad.append(f"{_rel(f)}:{i}: a measurement cited from the README (cite docs/DECISIONS.md)")
            for m in CITE_RX.finditer(line):
                doc = m.group(1).removeprefix("docs/")
                section = m.group(2).strip().lower()
                if not any(section == h or h.startswith(section) for h in heads[doc]):
                    bad.append(f"{_rel(f)}:{i}: {m.group(0)!r} (no such section in {doc})")
    return bad


def test_design_and_decisions_exist_with_their_sections():
    design, decisions = REPO / "docs" / "DESIGN.md", REPO / "docs" / "DECISIONS.md"
    assert design.exists() and decisions.exists()
    h = _headings(design)
    for section in ("stages", "canonical tables", "rerun and caching", "model"):
        assert any(x.startswith(section) for x in h), f"docs/DESIGN.md lacks a '{section}' section: {sorted(h)}"


def test_citation_check_finds_a_missing_section_and_a_readme_measurement(tmp_path):
    f = tmp_path / "x.py"
    f.write_text('# see README "Determinism"\n# lr 1e-3 (measured, README)\n'
                 '# see docs/DECISIONS.md "Room dropout"\n# docs/DESIGN.md "Rerun and caching"\n')
    bad = _citation_hits([f])
    assert len(bad) == 2 and ":1:" in bad[0] and ":2:" in bad[1], bad


def test_citations_of_doc_sections_resolve():
    bad = _citation_hits(_files())
    assert not bad, "\n".join(bad)



# ----------------------------------------------------------------------------- CI == README

def _readme_block(heading: str) -> list[str]:
    """Command lines of the first ```bash block under the README heading ``heading``."""
    text = (REPO / "README.md").read_text()
    m = re.search(rf"^#+\s+{re.escape(heading)}\s*$", text, re.M)
    assert m, f"README has no '{heading}' section"
    block = re.search(r"```bash\n(.*?)```", text[m.end():], re.S)
    assert block, f"README '{heading}' has no bash block"
    return [ln.split("  #")[0].strip() for ln in block.group(1).splitlines()
            if ln.strip() and not ln.strip().startswith("#")]


def _ci_lines() -> list[str]:
    return [ln.split("||")[0].strip() for ln in (REPO / ".ci" / "run").read_text().splitlines()]


def test_ci_and_make_run_the_readme_set_up_and_test_commands():
    setup, tests = _readme_block("Set up"), _readme_block("Tests")
    ci = _ci_lines()
    for cmd in setup:
        assert cmd in ci, f"README set-up command {cmd!r} is not what .ci/run runs"
    assert tests and tests[0] in ci, f"README test command {tests[:1]} is not what .ci/run runs"
    make = (REPO / "Makefile").read_text()
    for cmd in setup:  # the Makefile creates the environment with the same commands
        assert cmd.replace(".venv", "$(VENV)") in make, f"Makefile does not run {cmd!r}"
