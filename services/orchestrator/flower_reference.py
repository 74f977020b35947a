"""The flower research's own figures, printed beside flower results instead of the blackberry
Table 8.1 (pure). The research (chapters 5 and 6 of the reference) evaluated the flowers' vision
and plucking points on images and a measured dataset; it ran no flower harvest on an arm, so the
motion and end-effector sub-tasks have no figure and their rows say so.

* detection: FLOLO on the FloraDet test images (Table 5.1): precision 0.67, recall 0.68,
  mAP@0.5 0.68, all three species together (the research gives no per-species figure; it notes
  pansies as the hardest to classify). The row is the recall: the share of flowers found. The
  research gives no instance count for that test split, so no interval.
* pose (the plucking point): of the 20 % test split of its 300 measured flowers (100 per species,
  so 20 each), the upper-85 % line underestimated the cut depth (too shallow a cut) in one
  snapdragon, one pansy and two marigolds (section 6.6.2): 56 of 60 not too shallow.
"""

from __future__ import annotations

from typing import Sequence

from services.orchestrator.scoring import wilson_interval

#: How the twin's grader judges each flower sub-task (services.integration.flower_grading holds
#: the same thresholds as constants; a test checks they agree).
GRADED_LEGEND = (
    "Flower sub-tasks judged from the twin's truth: detection within 60 mm of a true apex; pose: the plucking point "
    "above the flower's true calyx base (too shallow, the research's underestimate) is U, else within 10 mm (C) / "
    "20 mm (P) of the true cut point (the upper-85 % line at the true diameter); approach: the pre-cut pose puts the jaws 40 mm beside the "
    "true stem (within 9 mm) at a depth in the cut band (C) or below it (P); ingestion: the stem lay in the jaws "
    "when they closed; cut: severed between the calyx base (Table 6.1's regression line at the true diameter, plus "
    "the flower's own calyx offset where the twin profile scatters it) and the band's end (the research's "
    "upper-85 % offset + 10 mm) below it (C), deeper, a long stem (P), above the calyx base (head damaged) or a "
    "miss (U); dispose: the jaws opened over the punnet; release: the flower left the jaws.")

#: The plucking-point test split per species: (flowers tested, not underestimated).
PLUCKING_TEST: dict[str, tuple[int, int]] = {"pansy": (20, 19), "snapdragon": (20, 19), "marigold": (20, 18)}
#: FLOLO's test metrics, all species together (Table 5.1).
FLOLO_PRECISION, FLOLO_RECALL, FLOLO_MAP50 = 0.67, 0.68, 0.68


def plucking_figure(species: Sequence[str] | None = None) -> tuple[float, float, float, int, int]:
    """(percent not underestimated, Wilson 95 % low, high, successes, trials) over ``species``
    (all three when None)."""
    names = list(species) if species else list(PLUCKING_TEST)
    n = sum(PLUCKING_TEST[s][0] for s in names if s in PLUCKING_TEST)
    k = sum(PLUCKING_TEST[s][1] for s in names if s in PLUCKING_TEST)
    lo, hi = wilson_interval(k, n)
    return 100.0 * k / n, 100.0 * lo, 100.0 * hi, k, n


def reference_rows(subtasks: Sequence[str], species: Sequence[str] | None = None) -> list[tuple[str, str, str]]:
    """(sub-task, figure, source) for every sub-task; "no figure" where the research has none."""
    rows = []
    for s in subtasks:
        if s == "detection":
            rows.append((s, f"{100 * FLOLO_RECALL:.0f} (recall)",
                         f"FLOLO, Table 5.1: precision {FLOLO_PRECISION:.2f}, mAP@0.5 {FLOLO_MAP50:.2f}; "
                         "all species together, no per-species figure, no instance count"))
        elif s == "pose":
            pct, lo, hi, k, n = plucking_figure(species)
            per = ", ".join(f"{name} {PLUCKING_TEST[name][1]}/{PLUCKING_TEST[name][0]}"
                            for name in (species or PLUCKING_TEST) if name in PLUCKING_TEST)
            rows.append((s, f"{pct:.1f} [{lo:.1f}-{hi:.1f}]",
                         f"plucking point not too shallow, {k}/{n} test flowers (6.6.2; {per})"))
        else:
            rows.append((s, "no figure", "the research ran no flower harvest on an arm"))
    return rows


def format_reference(subtasks: Sequence[str], species: Sequence[str] | None = None) -> str:
    """The reference block printed beside flower results."""
    rows = reference_rows(subtasks, species)
    heads = ("sub-task", "research %", "source")
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(heads)]
    out = ["Flower research's own figures (not the blackberry Table 8.1):",
           "  ".join(h.ljust(w) for h, w in zip(heads, widths))]
    out.append("-" * len(out[1]))
    out += ["  ".join(c.ljust(w) for c, w in zip(r, widths)) for r in rows]
    return "\n".join(out)
