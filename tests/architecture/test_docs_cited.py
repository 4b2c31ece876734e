"""Help texts and docstrings cite the contract where it is in the repository:
docs/conventions.md (issue 14: they cited CONVENTIONS.md §5, which is not in it)."""

from __future__ import annotations

from pathlib import Path

from app.cli import build_parser

ROOT = Path(__file__).resolve().parents[2]


def test_the_contract_is_in_docs():
    text = (ROOT / "docs" / "conventions.md").read_text(encoding="utf-8")
    for section in ("## 1. Sample frame", "## 3. Sampling", "## 5. Command-line contract"):
        assert section in text


def test_no_citation_outside_the_repository():
    for pkg in ("app", "calibration", "drivers", "common"):
        for p in (ROOT / pkg).rglob("*.py"):
            assert "CONVENTIONS.md" not in p.read_text(encoding="utf-8"), p


def test_help_cites_docs_conventions():
    sub = next(a for a in build_parser()._actions if a.dest == "command" or a.choices)
    helps = " ".join(p.format_help() for p in sub.choices.values())
    assert "docs/conventions.md §5" in helps and "CONVENTIONS.md" not in helps.replace(
        "docs/conventions.md", ""
    )
