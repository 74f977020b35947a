"""The thesis-grid benchmark side by side: the `ideal` profile, the `field` profile as the stack
is, and the `field` profile with the closed-loop features off, beside the thesis's Table 8.1.

Read from the three benchmark sections as written by ``harvest bench`` (``harvest.md``,
``harvest-field.md``, ``harvest-field-open-loop.md``: each holds its command, benchmark id,
profile hash and machine), graded view; nothing is re-measured here.

Run: ``python bench/profiles_table.py`` after the three benchmarks.
"""

from __future__ import annotations

import re

from services.integration.tables import results_dir, write_section

#: (section, column heading) in the order shown.
COLUMNS = (("harvest", "ideal"), ("harvest-field", "field"), ("harvest-field-open-loop", "field, open loop"))


def graded_rows(markdown: str) -> dict[str, tuple[str, str]]:
    """Sub-task -> (graded %, thesis %) from a benchmark section's first table."""
    rows: dict[str, tuple[str, str]] = {}
    for line in markdown.splitlines():
        if line.startswith("Per cell"):
            break
        cols = [c.strip() for c in line.strip().strip("|").split("|")]
        if line.startswith("| ") and len(cols) == 4 and cols[0] not in ("sub-task", "---"):
            rows[cols[0].strip("*")] = (cols[1], cols[3])
    return rows


def command_line(markdown: str) -> str:
    """The section's command and benchmark id (its first backticked command and id)."""
    cmd = re.search(r"`(harvest bench [^`]+)`", markdown)
    bench = re.search(r"benchmark id `([^`]+)`", markdown)
    sha = re.search(r"sha256 `([^`]+)`", markdown)
    return f"`{cmd.group(1) if cmd else '?'}` (`{bench.group(1) if bench else '?'}`, profile sha256 " \
           f"`{sha.group(1) if sha else '?'}`)"


def main() -> int:
    sections = {name: (results_dir() / f"{name}.md").read_text() for name, _ in COLUMNS}
    tables = {name: graded_rows(text) for name, text in sections.items()}
    subtasks = list(tables["harvest"])
    heads = ["sub-task"] + [h + " % [95% CI]" for _, h in COLUMNS] + ["thesis % [95% CI]"]
    lines = ["## Task-based benchmark by error profile (twin, graded view)", "",
             "Side by side from the three benchmark sections below, graded view, relative %: "
             + "; ".join(f"{h}: {command_line(sections[n])}" for n, h in COLUMNS)
             + ". Open loop switches off the re-centre correction with the in-palm camera, the retries and "
               "the step verification; the thesis column is its Table 8.1 (real hardware). "
               "`python bench/profiles_table.py` rebuilds this table from those sections.", "",
             "| " + " | ".join(heads) + " |", "|" + "---|" * len(heads)]
    for s in subtasks:
        cells = [tables[n].get(s, ("-", "-"))[0] for n, _ in COLUMNS]
        lines.append("| " + " | ".join([s] + cells + [tables["harvest"][s][1]]) + " |")
    md = "\n".join(lines)
    print(md)
    write_section("harvest-profiles", md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
