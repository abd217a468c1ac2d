"""The paper's results (Artinian et al., arXiv:2409.13522, section V) and which one a sweep compares with.

Section V runs three experiments with three real objects (1 rubber band, 2 braided steel cable,
3 sheathed cable):

- experiment 1 (V-A, bi-arm): 35 tests with different desired and initial shapes, over the three objects
  together (the paper does not split them by object): 6 converge above 1 mm, 4 of those failed
  (> 3 mm), so 29 end below 1 mm;
- experiment 2 (V-B, repeatability): one target reached in 5 consecutive tests from hand-set initial
  shapes (initial error 90-160 mm); all but the 4th end below 1 mm (4 of 5); the object is not named;
- experiment 3 (V-C, one arm, s = 0 clamped, Jacobian over n0 and m0 only): one test is shown (initial,
  final and desired shapes, error over time); no count or final error is given.

Table II gives the mean and inter-test standard deviation of the cosine similarity "over all tests" for
each object and for ARAP-SS (Shetab-Bushehri et al. 2022).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import pandas as pd

__all__ = ["PaperExperiment", "EXPERIMENTS", "PAPER_COSINE", "PAPER_ARAP_COSINE", "experiment_for", "comparison",
           "pooled_comparison", "seed_ranges", "COUNT_READING", "OTHER_READING_BELOW_1MM"]

# Table II: cosine similarity, mean and inter-test std (objects 1-3, and the ARAP-SS method)
PAPER_COSINE = {"rubber_band": (0.9884, 0.0082), "steel_cable": (0.9792, 0.0349), "sheathed_cable": (0.9771, 0.0154)}
PAPER_ARAP_COSINE = (0.8483, 0.0379)


@dataclass(frozen=True)
class PaperExperiment:
    """One of section V's experiments; counts are None where the paper gives none."""

    number: int
    section: str
    title: str
    trials: int | None
    below_1mm: int | None
    above_1mm: int | None  # failed included
    failed: int | None  # > 3 mm
    says: str  # what the paper reports, in one sentence


EXPERIMENTS = {
    1: PaperExperiment(1, "V-A", "bi-arm shape control", 35, 29, 6, 4,
                       "35 bi-arm tests with different desired and initial shapes, over its three objects together "
                       "(rubber band, steel cable, sheathed cable; the split per object is not given): 29 below 1 mm, "
                       "6 above 1 mm, 4 of which failed (> 3 mm), from a poor estimate of Γ0 at t = 0 or an "
                       "unattainable target"),
    2: PaperExperiment(2, "V-B", "repeatability", 5, 4, 1, None,
                       "one target reached in 5 consecutive tests from hand-set initial shapes (initial error "
                       "90-160 mm): 4 of 5 below 1 mm (all but the 4th; the object and the 4th test's final "
                       "error are not given)"),
    3: PaperExperiment(3, "V-C", "one arm, s = 0 clamped", None, None, None, None,
                       "one test with s = 0 clamped and one arm at s = L, the Jacobian over n0 and m0 only, shown "
                       "as initial, final and desired shapes and the error over time; no count of tests and no "
                       "final error are given"),
}


# Experiment 1's text, "only 6 converge with a final error larger than 1 mm ... also 4 cases of failure",
# read two ways: the 4 failures among the 6 (29 of 35 below 1 mm) or beside them (6 + 4 above: 25 of 35)
OTHER_READING_BELOW_1MM = 25
COUNT_READING = ("The paper's count is read as 29 of 35 below 1 mm: its text, \"only 6 converge with a final error larger "
                 "than 1 mm ... also 4 cases of failure\", is taken as 6 above 1 mm of which 4 failed, because a failure "
                 "(final error > 3 mm) is itself an end above 1 mm and the 6 + 29 make its 35 tests; the other reading, 4 "
                 "failures beside the 6, gives 25 of 35 (its row below).")


def experiment_for(meta: dict[str, Any], tasks: set[str]) -> PaperExperiment | None:
    """The paper's experiment a sweep repeats: a repeatability battery is experiment 2; a battery whose
    trials are all single-arm is experiment 3; any other battery is experiment 1. None without a
    ``sweep.json`` (a single run, or run directories gathered by hand): the paper's counts are over
    batteries of tests."""
    if not meta or not meta.get("battery"):
        return None
    if meta.get("kind") == "repeatability":
        return EXPERIMENTS[2]
    if tasks and tasks <= {"single_arm"}:
        return EXPERIMENTS[3]
    return EXPERIMENTS[1]


def seed_ranges(seeds: list[int]) -> str:
    """``[0, 1, 2, 5, 7, 8]`` -> ``"0-2, 5, 7-8"``."""
    out: list[str] = []
    s = sorted(set(seeds))
    i = 0
    while i < len(s):
        j = i
        while j + 1 < len(s) and s[j + 1] == s[j] + 1:
            j += 1
        out.append(str(s[i]) if i == j else f"{s[i]}-{s[j]}")
        i = j + 1
    return ", ".join(out)


def _share(n: int | None, of: int | None) -> float:
    return n / of if n is not None and of else math.nan


def _count_table(exp: PaperExperiment, columns: dict[str, dict[str, Any]]) -> pd.DataFrame:
    """Counts and shares of each summary in ``columns`` (name -> paper_summary) beside ``exp``'s."""
    assert exp.trials is not None
    paper = f"paper (exp. {exp.number})"
    rows: dict[str, list[Any]] = {}
    counted = {name: s["converged"] + s["above_1mm"] for name, s in columns.items()}  # errors etc. apart
    rows["tests with an outcome"] = [*counted.values(), exp.trials]
    rows["below 1 mm (mean over the markers)"] = [*(s["converged"] for s in columns.values()), exp.below_1mm]
    if exp.number == 1:
        rows["below 1 mm, the other reading of the paper's count"] = [*(s["converged"] for s in columns.values()), OTHER_READING_BELOW_1MM]
    rows["below 1 mm at every marker (per-point max)"] = [*(s.get("max_below_1mm") for s in columns.values()), None]
    rows["above 1 mm (failed included)"] = [*(s["above_1mm"] for s in columns.values()), exp.above_1mm]
    rows["failed (> 3 mm)"] = [*(s["failed"] for s in columns.values()), exp.failed]
    table = pd.DataFrame(rows, index=[*columns, paper]).T.astype("Int64")
    first = next(iter(columns))  # the share of ours beside the paper's (each object's column keeps its counts only)
    table[f"{first}, share"] = [_share(None if pd.isna(v) else int(v), counted[first]) for v in table[first]]
    table[f"{paper}, share"] = [_share(None if pd.isna(v) else int(v), exp.trials) for v in table[paper]]
    table.index.name = ""
    return table


def comparison(exp: PaperExperiment | None, summary: dict[str, Any], objects: list[str],
               conditions: str = "") -> tuple[str, pd.DataFrame | None]:
    """(a paragraph, a table ours vs the paper or None) comparing a sweep's counts with ``exp``;
    ``conditions`` (how ours was measured and how a trial stops) is said beside the paper's numbers."""
    if exp is None:
        return ("Not a battery (no sweep.json): the paper's counts are over batteries of tests (experiment 1: "
                "29 of 35 below 1 mm over its three objects), so none is compared here."), None
    where = ", ".join(objects) or "?"
    text = f"Paper, experiment {exp.number} (section {exp.section}, {exp.title}): {exp.says}. Here: {summary['trials']} trials on {where}."
    if exp.number == 1:
        text += (" The paper's 35 tests span its three objects; a sweep runs one object, so compare the shares "
                 "rather than the counts (or compare the three objects' sweeps together with dloctl report A B C, "
                 "which pools them into one row). " + COUNT_READING)
    if conditions:
        text += " " + conditions
    if exp.trials is None:
        return text, None
    return text, _count_table(exp, {"ours": summary})


def pooled_comparison(exp: PaperExperiment, pooled: dict[str, Any], per_object: dict[str, dict[str, Any]],
                      conditions: str = "") -> tuple[str, pd.DataFrame]:
    """(a paragraph, a table) for the sweeps of one battery on several objects pooled into one row of
    ours beside ``exp``'s counts (experiment 1's 35 tests span the paper's three objects), with each
    object's own column."""
    text = (f"Paper, experiment {exp.number} (section {exp.section}, {exp.title}): {exp.says}. Ours pooled over "
            f"{len(per_object)} objects ({', '.join(per_object)}): {pooled['trials']} trials, "
            f"{pooled['converged']} below 1 mm. " + COUNT_READING)
    if conditions:
        text += " " + conditions
    return text, _count_table(exp, {"ours, pooled": pooled, **{f"ours, {o}": s for o, s in per_object.items()}})
