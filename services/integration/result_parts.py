"""A benchmark section made of parts: ``<results>/<section>.<part>.part`` files joined under one
heading into ``<results>/<section>.md``, so two runs of one benchmark that measure different things
(the ideal twin, a field profile beside it) never overwrite each other's table."""

from __future__ import annotations

from pathlib import Path


def write_part(section: str, heading: str, part: str, markdown: str) -> Path:
    """Store ``markdown`` as part ``part`` of ``section`` and rebuild the section (its parts in name
    order under ``heading``) and BENCHMARKS.md; returns the section's path."""
    from services.integration.tables import results_dir, write_section

    results = results_dir()
    results.mkdir(parents=True, exist_ok=True)
    (results / f"{section}.{part}.part").write_text(markdown.rstrip() + "\n")
    parts = [p.read_text().rstrip() for p in sorted(results.glob(f"{section}.*.part"))]
    return write_section(section, heading.rstrip() + "\n\n" + "\n\n".join(parts))


def profile_label(profile) -> str:
    """How a report names an error profile: its name and the first 12 hex digits of its sha256
    (as ``harvest bench`` names it)."""
    return f"`{profile.name}` (sha256 `{profile.sha256[:12]}`)"


def beside_ideal(name_or_path: str) -> list:
    """The profiles an evaluation on ``name_or_path`` reports: ``[ideal]`` for the shipped ideal
    file, else ``[ideal, that profile]`` (read by :func:`services.twin.errors.load_profile`, as
    ``harvest bench`` reads it; :class:`~services.twin.errors.ProfileError` on a bad one)."""
    from services.twin.errors import load_profile

    profile, ideal = load_profile(name_or_path), load_profile("ideal")
    return [ideal] if profile.sha256 == ideal.sha256 else [ideal, profile]


def applied_parameters(profile, names) -> str:
    """A report's sentence listing the parameters ``names`` of ``profile`` that an evaluation
    applies, each with its value, unit and source."""
    p = profile.parameters
    return f"Applied from `{profile.name}`: " + "; ".join(
        f"`{k}` {p[k].value:g} {p[k].unit} ({p[k].source})" for k in names) + "."
