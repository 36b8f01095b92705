"""C3's block results as values that add up: counts are sums, margins minima, worst rows merged.

Adding is order-free (worst rows are sorted by (margin, cell index, input index)), which is what makes
the report identical for every chunk size, worker count, and for a run resumed from a checkpoint.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

WORST = 5  # worst rows kept per group
GROUPS = ("violated", "inconclusive", "tightest")
SUBCHECKS = ("b_domain", "c_output", "d_relation")


def merge_worst(rows: list) -> list:
    """The WORST rows with the smallest (margin, cell index, input index): deterministic."""
    return sorted(rows, key=lambda r: r["key"])[:WORST]


@dataclass
class Tally:
    """One sub-check of C3 over some cells: failures, violated ones, the smallest margin, worst rows."""

    failed: int = 0
    violated: int = 0
    min_margin: float = math.inf
    worst: dict[str, list[dict]] = field(default_factory=dict)  # group -> rows, each with its sort "key"

    def __add__(self, other: Tally) -> Tally:
        worst = {}
        for g in GROUPS:
            rows = self.worst.get(g, []) + other.worst.get(g, [])
            if rows:
                worst[g] = merge_worst(rows)
        return Tally(
            self.failed + other.failed, self.violated + other.violated, min(self.min_margin, other.min_margin), worst
        )

    def add_rows(self, group: str, rows: list[dict]) -> None:
        self.worst[group] = merge_worst(self.worst.get(group, []) + rows)

    @property
    def inconclusive(self) -> int:
        return self.failed - self.violated

    def to_json(self) -> dict:
        return {"failed": self.failed, "violated": self.violated, "min_margin": self.min_margin, "worst": self.worst}

    @staticmethod
    def from_json(obj: dict) -> Tally:
        worst = {
            g: [{**row, "key": (row["key"][0], tuple(row["key"][1]), row["key"][2])} for row in rows]
            for g, rows in obj["worst"].items()
        }
        return Tally(int(obj["failed"]), int(obj["violated"]), float(obj["min_margin"]), worst)


@dataclass
class StepResult:
    """C3 over a block of T-cover cells (or, added up, over all of them)."""

    cells: int = 0
    out_cells: int = 0
    active_cells: int = 0
    pairs: int = 0
    exempt: int = 0
    nonfinite: int = 0
    b_domain: Tally = field(default_factory=Tally)
    c_output: Tally = field(default_factory=Tally)
    d_relation: Tally = field(default_factory=Tally)
    failures: list = field(default_factory=list, repr=False)  # (x, x_hat, u_hat) rows for the trainer only

    COUNTS = ("cells", "out_cells", "active_cells", "pairs", "exempt", "nonfinite")

    def tally(self, name: str) -> Tally:
        return getattr(self, name)

    def __add__(self, other: StepResult) -> StepResult:
        out = StepResult(**{k: getattr(self, k) + getattr(other, k) for k in self.COUNTS})
        for name in SUBCHECKS:
            setattr(out, name, self.tally(name) + other.tally(name))
        return out

    @property
    def failed_pairs(self) -> int:
        """(cell, input) pairs failing any sub-check, counted once per sub-check at most (the largest)."""
        return max(self.tally(name).failed for name in SUBCHECKS)

    def counts(self) -> dict:
        """The report's counts, in its historical order."""
        out = {k: getattr(self, k) for k in self.COUNTS}
        out.update({f"{name}_failed": self.tally(name).failed for name in SUBCHECKS})
        out.update({f"{name}_violated": self.tally(name).violated for name in SUBCHECKS})
        out.update({f"{name}_inconclusive": self.tally(name).inconclusive for name in SUBCHECKS})
        return out

    def to_json(self) -> dict:
        return {**{k: getattr(self, k) for k in self.COUNTS}, **{n: self.tally(n).to_json() for n in SUBCHECKS}}

    @staticmethod
    def from_json(obj: dict) -> StepResult:
        out = StepResult(**{k: int(obj[k]) for k in StepResult.COUNTS})
        for name in SUBCHECKS:
            setattr(out, name, Tally.from_json(obj[name]))
        return out


def total(results) -> StepResult:
    out = StepResult()
    for r in results:
        out = out + r
    return out
