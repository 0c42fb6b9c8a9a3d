"""docs/benchmarks.md is shared by every benchmark: each one replaces its own section and keeps the others."""

from __future__ import annotations

from pathlib import Path

BENCHMARKS_MD = Path(__file__).resolve().parents[1] / "docs" / "benchmarks.md"


def publish(section: str, *, write: bool) -> None:
    """Print this benchmark's section and, with ``write``, put it into docs/benchmarks.md (:func:`write_section`)."""
    print(section)
    if write:
        write_section(BENCHMARKS_MD, section)


def write_section(path: Path, section: str) -> None:
    """Replace this benchmark's section of the shared file, keeping the others."""
    existing = path.read_text(encoding="utf-8") if path.exists() else "# Benchmarks\n\n"
    section = section.rstrip("\n") + "\n\n"  # a blank line before the next section's heading, whoever wrote it
    heading = section.split("\n", 1)[0]
    start = existing.find(heading)
    if start < 0:
        updated = existing.rstrip("\n") + "\n\n" + section
    else:
        end = existing.find("\n## ", start + len(heading))
        updated = existing[:start] + section + ("" if end < 0 else existing[end + 1:])
    tmp = path.with_suffix(".md.tmp")
    tmp.write_text(updated, encoding="utf-8")
    tmp.replace(path)
