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


def rank_margin(margin):
    """Margins as they are ranked: NaN (a non-finite evaluation) counts as the worst, -inf."""
    import numpy as np

    return np.where(np.isnan(margin), -np.inf, margin)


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

    def record(self, margin, failed, viol, worst_first, row) -> None:
        """Add a batch of this sub-check: failures, violated ones (failed at a genuine counterexample),
        the smallest margin and the worst rows per group. ``worst_first(sel, key)`` gives at least the
        first WORST of rows ``sel`` in the merge's order; ``row(i, key_i, status)`` a row's entry."""
        import numpy as np

        violated = failed & viol
        self.failed += int(failed.sum())
        self.violated += int(violated.sum())
        key = rank_margin(margin)
        self.min_margin = min(self.min_margin, float(np.min(key)))
        for group, mask in (("violated", violated), ("inconclusive", failed & ~viol), ("tightest", None)):
            sel = np.arange(len(margin)) if mask is None else np.nonzero(mask)[0]
            if len(sel) == 0:
                continue
            status = lambda i: "violated" if violated[i] else ("inconclusive" if failed[i] else "pass")  # noqa: E731
            self.add_rows(group, [row(i, float(key[i]), status(i)) for i in worst_first(sel, key)[:WORST]])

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


@dataclass(frozen=True)
class FormMiss:
    """A point of a leaf where the case's float64 code left the closed-loop form of one of its functions
    (``certifier.bounds.successors``' audit): the case computes another function under affine forms. Any such
    point fails C1; the worst one is reported (largest gap, non-finite values first, ties by the point)."""

    function: str  # "f", "f_hat" or "h - h_hat"
    point: tuple[float, ...]  # (x, x_hat, u_hat)
    excess: float  # how far outside the enclosure and its allowance (inf: a non-finite value)

    def rank(self) -> tuple:
        return (-self.excess, self.point, self.function)

    def worse(self, other: FormMiss | None) -> FormMiss:
        return self if other is None or self.rank() <= other.rank() else other

    def to_json(self) -> dict:
        excess = self.excess if math.isfinite(self.excess) else None  # None: a non-finite value of the case
        return {"function": self.function, "point": list(self.point), "excess": excess}

    @staticmethod
    def from_json(obj: dict | None) -> FormMiss | None:
        if obj is None:
            return None
        excess = math.inf if obj["excess"] is None else float(obj["excess"])
        return FormMiss(str(obj["function"]), tuple(float(v) for v in obj["point"]), excess)


BOUNDS = ("lipschitz", "interval", "linear", "closed_loop")


@dataclass
class Wins:
    """How often each sound bound was the tightest, for one margin (over every leaf that computed it)."""

    lipschitz: int = 0
    interval: int = 0
    linear: int = 0
    closed_loop: int = 0

    def __add__(self, other: Wins) -> Wins:
        return Wins(*(getattr(self, b) + getattr(other, b) for b in BOUNDS))

    def add(self, bound: str, count: int) -> None:
        """``count`` more wins for the level named ``bound`` (one of ``BOUNDS``)."""
        if bound not in BOUNDS:
            raise KeyError(bound)
        setattr(self, bound, getattr(self, bound) + count)

    def to_json(self) -> dict:
        return {b: getattr(self, b) for b in BOUNDS}


@dataclass
class BoundWins:
    """Which bound decided the out test (an upper bound of z), kappa (K's range), the exemption, (b), (c)
    and (d) (a lower bound of z)."""

    out: Wins = field(default_factory=Wins)
    kappa: Wins = field(default_factory=Wins)
    d: Wins = field(default_factory=Wins)
    exempt: Wins = field(default_factory=Wins)
    b: Wins = field(default_factory=Wins)
    c: Wins = field(default_factory=Wins)

    KINDS = ("out", "kappa", "d", "exempt", "b", "c")

    def __add__(self, other: BoundWins) -> BoundWins:
        return BoundWins(*(getattr(self, k) + getattr(other, k) for k in self.KINDS))

    def to_json(self) -> dict:
        return {k: getattr(self, k).to_json() for k in self.KINDS}

    @staticmethod
    def from_json(obj: dict) -> BoundWins:
        return BoundWins(*(Wins(**{b: int(obj.get(k, {}).get(b, 0)) for b in BOUNDS}) for k in BoundWins.KINDS))


@dataclass
class TreeStats:
    """The refinement of some root cells: what the leaves were, how deep, and which bounds decided."""

    roots: int = 0  # root (cell, input) pairs refined (root cells out at once are not among them)
    tests: int = 0  # leaves tested at all (evaluations, plus leaves found out or missing T first)
    leaves: int = 0  # final leaves: out, exempt, passed or failed
    dropped: int = 0  # leaves that cannot meet T (no point of R in them)
    split: int = 0  # leaves split into two
    depth: dict[int, int] = field(default_factory=dict)  # final leaves by depth (the number of halvings)
    max_levels: tuple[int, ...] = ()  # per dimension, the most halvings of a final leaf
    peak_leaves: int = 0  # leaves held at once (memory), at most
    wins: BoundWins = field(default_factory=BoundWins)
    mismatch: int = 0  # rows where the audit found the case's own f outside its closed-loop forms (no bound)
    form_miss: FormMiss | None = None  # the worst such point: C1 fails

    def note_audit(self, audit) -> None:
        """Count the rows of a ``successors.Audit`` that missed and keep the worst point."""
        import numpy as np

        from certifier.bounds.successors import FUNCTIONS

        rows = np.nonzero(audit.miss)[0]
        self.mismatch += len(rows)
        for i in rows:
            miss = FormMiss(FUNCTIONS[int(audit.function[i])], tuple(audit.point[i].tolist()), float(audit.excess[i]))
            self.form_miss = miss.worse(self.form_miss)

    def finish(self, lvl) -> None:
        """Count final leaves with these levels (rows of per-dimension halvings)."""
        import numpy as np

        if len(lvl) == 0:
            return
        self.leaves += len(lvl)
        d, c = np.unique(lvl.sum(axis=1), return_counts=True)
        for depth, count in zip(d.tolist(), c.tolist()):
            self.depth[depth] = self.depth.get(depth, 0) + count
        top = lvl.max(axis=0).tolist()
        self.max_levels = tuple(top) if not self.max_levels else tuple(max(a, b) for a, b in zip(self.max_levels, top))

    def __add__(self, other: TreeStats) -> TreeStats:
        depth = dict(self.depth)
        for k, v in other.depth.items():
            depth[k] = depth.get(k, 0) + v
        a, b = self.max_levels, other.max_levels
        levels = tuple(max(x, y) for x, y in zip(a, b)) if a and b else (a or b)
        return TreeStats(
            self.roots + other.roots,
            self.tests + other.tests,
            self.leaves + other.leaves,
            self.dropped + other.dropped,
            self.split + other.split,
            dict(sorted(depth.items())),
            levels,
            max(self.peak_leaves, other.peak_leaves),
            self.wins + other.wins,
            self.mismatch + other.mismatch,
            other.form_miss if self.form_miss is None else self.form_miss.worse(other.form_miss),
        )

    def to_json(self) -> dict:
        return {
            "roots": self.roots,
            "tests": self.tests,
            "leaves": self.leaves,
            "dropped": self.dropped,
            "split": self.split,
            "depth": {str(k): v for k, v in sorted(self.depth.items())},
            "max_levels": list(self.max_levels),
            "peak_leaves": self.peak_leaves,
            "wins": self.wins.to_json(),
            "closed_loop_mismatch": self.mismatch,
            "closed_loop_miss": None if self.form_miss is None else self.form_miss.to_json(),
        }

    @staticmethod
    def from_json(obj: dict) -> TreeStats:
        return TreeStats(
            int(obj["roots"]),
            int(obj["tests"]),
            int(obj["leaves"]),
            int(obj["dropped"]),
            int(obj["split"]),
            {int(k): int(v) for k, v in obj["depth"].items()},
            tuple(int(v) for v in obj["max_levels"]),
            int(obj["peak_leaves"]),
            BoundWins.from_json(obj["wins"]),
            int(obj.get("closed_loop_mismatch", 0)),
            FormMiss.from_json(obj.get("closed_loop_miss")),
        )


@dataclass
class StepResult:
    """C3 over a block of T-cover cells (or, added up, over all of them)."""

    cells: int = 0
    out_cells: int = 0
    active_cells: int = 0
    pairs: int = 0
    exempt: int = 0
    nonfinite: int = 0
    evaluations: int = 0  # (cell, input) pairs whose K and successors were evaluated, at every depth
    b_domain: Tally = field(default_factory=Tally)
    c_output: Tally = field(default_factory=Tally)
    d_relation: Tally = field(default_factory=Tally)
    tree: TreeStats | None = None  # adaptive refinement only
    failures: list = field(default_factory=list, repr=False)  # (x, x_hat, u_hat, half-widths) rows: the trainer only

    COUNTS = ("cells", "out_cells", "active_cells", "pairs", "exempt", "nonfinite", "evaluations")

    def tally(self, name: str) -> Tally:
        return getattr(self, name)

    def __add__(self, other: StepResult) -> StepResult:
        out = StepResult(**{k: getattr(self, k) + getattr(other, k) for k in self.COUNTS})
        for name in SUBCHECKS:
            setattr(out, name, self.tally(name) + other.tally(name))
        if self.tree is not None or other.tree is not None:
            out.tree = (self.tree or TreeStats()) + (other.tree or TreeStats())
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
        out = {**{k: getattr(self, k) for k in self.COUNTS}, **{n: self.tally(n).to_json() for n in SUBCHECKS}}
        out["tree"] = None if self.tree is None else self.tree.to_json()
        return out

    @staticmethod
    def from_json(obj: dict) -> StepResult:
        out = StepResult(**{k: int(obj[k]) for k in StepResult.COUNTS})
        for name in SUBCHECKS:
            setattr(out, name, Tally.from_json(obj[name]))
        out.tree = None if obj.get("tree") is None else TreeStats.from_json(obj["tree"])
        return out


@dataclass
class InitialResult:
    """C2 over a range of root initial cells (or, added up, over all of them): counts are sums, the
    smallest best-witness margin a minimum, the worst rows per group merged by their key (margin, halvings,
    cell index): order-free, so C2's report is the same for any chunk size, block split or worker count."""

    evaluated: int = 0  # (cell, witness) pairs, at every halving
    failed: int = 0
    violated: int = 0
    nonfinite: int = 0
    split: int = 0
    leaves: int = 0
    lowest: float = math.inf
    worst: dict[str, list[dict]] = field(default_factory=dict)  # group -> rows, each with its sort "key"

    COUNTS = ("evaluated", "failed", "violated", "nonfinite", "split", "leaves")

    def __add__(self, other: InitialResult) -> InitialResult:
        out = InitialResult(**{k: getattr(self, k) + getattr(other, k) for k in self.COUNTS})
        out.lowest = min(self.lowest, other.lowest)
        for g in GROUPS:
            self_rows, other_rows = self.worst.get(g, []), other.worst.get(g, [])
            if self_rows or other_rows:
                out.worst[g] = merge_worst(self_rows + other_rows)
        return out

    def add_rows(self, group: str, rows: list[dict]) -> None:
        self.worst[group] = merge_worst(self.worst.get(group, []) + rows)


def total(results) -> StepResult:
    out = StepResult()
    for r in results:
        out = out + r
    return out
