"""Adaptive refinement: the rule that decides a cell, and the tree of one map it grows.

The rule (:func:`decide`) is a small pure function of the spec, the cell's level, how many
samples it inherited and the pass/fail of a prefix of its sequence; it answers one of

- :class:`Sample` — positions up to ``upto`` are needed before anything can be decided;
- :class:`Leaf` — the cell is a leaf with this verdict;
- :class:`Split` — split the cell into its 2^d children.

Stages of a refined cell (docs/statistics.md §5), with n0 = :meth:`JobSpec.probe_at` and
N = :meth:`JobSpec.n_cert_at` of its level:

1. *probe*, positions [0, n0): all fail → ``violated`` leaf (not split); some fail →
   split (a ``violated`` leaf at the deepest level); none fails → the body;
2. *body*, positions [n0, N), in blocks: a block with a failure ends the cell — split, or
   a ``violated`` leaf at the deepest level — once every block before it is known; no
   failure in all N → ``certified`` (``inconclusive`` when N is below the certification
   count, i.e. ``certify.samples_per_cell`` set lower).

The blocks are fixed by the spec and the inherited count alone (:func:`unit_ranges`): the
first ``inherited`` positions (simulated by ancestors), then ``certify.chunk`` positions at
a time. A decision therefore depends on a prefix of the sequence whose length is fixed by
the results before it, never on which unit happened to finish first. Without refinement
(``levels = 0``) a cell is sampled to N in one stage and then decided, as a grid always was.

:class:`MapTree` applies the rule to one grid cell of one fidelity × controller map: it
takes unit results in any order, decides cells as soon as their prefix is known, creates
children that start with their parent's samples inside their box (the parent's
simulations are reused, never repeated) and says which ranges it wants next. It knows
nothing about unit ids, Arrow or simulators, so the in-process loop, the merge (which
replays it from the results) and a service can all drive the same code.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from bpicert.shared.mc.envelope import Cell
from bpicert.shared.mc.sampling import child_slots, tree_of
from bpicert.shared.mc.spec import JobSpec
from bpicert.shared.mc.verdict import Verdict, cell_verdict

__all__ = [
    "Sample",
    "Leaf",
    "Split",
    "Decision",
    "decide",
    "unit_ranges",
    "range_at",
    "block_end",
    "Node",
    "MapTree",
]

B = NDArray[np.bool_]


@dataclass(frozen=True, slots=True)
class Sample:
    """Positions ``[0, upto)`` of the cell's sequence are needed for the next decision."""

    upto: int


@dataclass(frozen=True, slots=True)
class Leaf:
    """A leaf with ``verdict``, decided on the first ``used`` positions."""

    verdict: Verdict
    used: int


@dataclass(frozen=True, slots=True)
class Split:
    """Split into the 2^d children, decided on the first ``used`` positions."""

    used: int


Decision = Sample | Leaf | Split


def _segments(spec: JobSpec, level: int, inherited: int) -> list[tuple[int, int]]:
    """The stretches a cell's own units cut into blocks of ``certify.chunk``, each from
    its start: [inherited, n0) and [max(inherited, n0), N) (only [0, N) without
    refinement). A unit never straddles the probe's end."""
    n = spec.n_cert_at(level)
    if not spec.refine.levels:
        return [(0, n)] if n else []
    n0 = spec.probe_at(level)
    segs = [(inherited, n0), (max(inherited, n0), n)]
    return [(lo, hi) for lo, hi in segs if hi > lo]


def range_at(spec: JobSpec, level: int, inherited: int, start: int) -> tuple[int, int] | None:
    """The unit range of a cell that starts at ``start``, or None if none does (O(1))."""
    chunk = spec.certify.chunk
    for lo, hi in _segments(spec, level, inherited):
        if lo <= start < hi:
            if (start - lo) % chunk:
                return None
            return start, min(start + chunk, hi)
    return None


def unit_ranges(spec: JobSpec, level: int, inherited: int) -> list[tuple[int, int]]:
    """Every range ``[a, b)`` a cell's own units cover, from ``inherited`` to N."""
    chunk = spec.certify.chunk
    return [
        (a, min(a + chunk, hi))
        for lo, hi in _segments(spec, level, inherited)
        for a in range(lo, hi, chunk)
    ]


def block_end(spec: JobSpec, level: int, inherited: int, position: int) -> int:
    """End of the block that holds ``position``: the inherited samples are one block,
    then every unit range is one (O(1))."""
    if position < inherited:
        return inherited
    chunk = spec.certify.chunk
    for lo, hi in _segments(spec, level, inherited):
        if lo <= position < hi:
            return min(lo + ((position - lo) // chunk + 1) * chunk, hi)
    raise ValueError(f"position {position} is past the cell's samples")


def decide(spec: JobSpec, level: int, inherited: int, passed: B) -> Decision:
    """The refinement rule (module docstring): what a cell with ``inherited`` samples from
    its ancestors and the pass/fail ``passed`` of its first ``len(passed)`` positions is.

    Pure: the answer depends only on ``passed[:k]`` for a ``k`` fixed by the spec,
    ``level``, ``inherited`` and ``passed[:k]`` itself.
    """
    n = spec.n_cert_at(level)
    m = len(passed)
    if not spec.refine.levels:
        if m < n:
            return Sample(n)
        k = int(n - np.count_nonzero(passed[:n]))
        return Leaf(cell_verdict(n, k, spec.certify.epsilon, spec.delta_at(level)), n)
    deepest = level >= spec.refine.levels
    n0 = spec.probe_at(level)
    if m < n0:
        return Sample(n0)
    probe = passed[:n0]
    if n0 and not probe.any():
        return Leaf(Verdict.VIOLATED, n0)
    if not probe.all():
        return Leaf(Verdict.VIOLATED, n0) if deepest else Split(n0)
    bad = np.flatnonzero(~passed[n0:m])
    if bad.size:
        end = block_end(spec, level, inherited, n0 + int(bad[0]))
        if end > m:
            return Sample(end)
        return Leaf(Verdict.VIOLATED, end) if deepest else Split(end)
    if m < n:
        return Sample(n)
    return Leaf(cell_verdict(n, 0, spec.certify.epsilon, spec.delta_at(level)), n)


@dataclass(eq=False)
class Node:
    """One evaluated cell of one map.

    inherited : how many samples of its sequence came from the parent (already
    simulated); decision : None while undecided; held : the samples the cell keeps once
    decided (its decision's prefix, or all it inherited if that is more); children :
    after a split. :attr:`gid` are the tree-wide numbers of the known prefix.
    """

    cell: Cell
    inherited: int
    parts: list[NDArray[np.int64]]
    known: int = 0
    decision: Decision | None = None
    held: int = 0
    children: list[Node] = field(default_factory=list)
    need: int = 0
    handed: int = 0
    #: fed ranges past the known prefix: start → (stop, gid, any failure)
    pending: dict[int, tuple[int, NDArray[np.int64], bool]] = field(default_factory=dict)

    @property
    def gid(self) -> NDArray[np.int64]:
        """Tree-wide sample numbers of the known prefix (shape ``(known,)``)."""
        if len(self.parts) != 1:
            self.parts = [np.concatenate(self.parts) if self.parts else np.zeros(0, np.int64)]
        return self.parts[0]

    @property
    def leaf(self) -> bool:
        return isinstance(self.decision, Leaf)

    @property
    def verdict(self) -> Verdict:
        """The leaf's verdict, ``split`` for a split cell."""
        if isinstance(self.decision, Leaf):
            return self.decision.verdict
        if isinstance(self.decision, Split):
            return Verdict.SPLIT
        raise ValueError(f"{self.cell.cell_id} is not decided")

    def walk(self) -> Iterator[Node]:
        """This node and its descendants, depth first (children in index order)."""
        stack = [self]
        while stack:
            node = stack.pop()
            yield node
            stack.extend(reversed(node.children))


class MapTree:
    """The refinement of one grid cell in one map, driven by unit results.

    :meth:`take` hands out the ranges to simulate next; :meth:`feed` takes the pass/fail
    of a handed-out range, in any order; the tree is :attr:`done` when every cell is
    decided. Sample numbers (``gid``) count the fed samples in the order they were fed,
    and :attr:`passed` holds their pass/fail. Work per fed range is proportional to the
    range (a cell is re-decided only when its prefix reaches what it needs or a new
    failure arrives), so a cell of millions of one-sample units stays linear.
    """

    def __init__(self, spec: JobSpec, root: Cell) -> None:
        self.spec = spec
        self.tree = tree_of(spec)
        self.root = Node(root, 0, [])
        self.nodes: dict[str, Node] = {root.cell_id: self.root}
        self.open: dict[str, Node] = {root.cell_id: self.root}
        self._buf = np.zeros(0, bool)
        self.n_fed = 0
        self._step(self.root, force=True)

    @property
    def passed(self) -> B:
        """Pass/fail of every fed sample, by ``gid`` (shape ``(n_fed,)``)."""
        return self._buf[: self.n_fed]

    def feed(self, cell_id: str, start: int, stop: int, passed: B) -> NDArray[np.int64] | None:
        """Record the pass/fail of positions ``[start, stop)`` of a cell's sequence and
        decide what can be decided. Returns the ``gid`` given to those samples, or None
        when the cell was decided before this range counted (a range simulated past a
        decision: dropped).

        Raises ``KeyError`` for a cell the tree has not created and ``ValueError`` for a
        range that is not one of the cell's unit ranges, or that was fed already.
        """
        counted, first = self.feed_run(cell_id, [(start, stop)], passed)
        return np.arange(first, first + stop - start, dtype=np.int64) if counted[0] else None

    def feed_run(
        self, cell_id: str, ranges: Sequence[tuple[int, int]], passed: B
    ) -> tuple[list[bool], int]:
        """:meth:`feed` of several ranges of one cell, in order; ``passed`` holds their
        results concatenated (shape ``(sum of the ranges' lengths,)``).

        The same decisions and gids as one :meth:`feed` per range, with the array work
        done once per run (a cell of a million one-sample units). Returns which ranges
        counted (the others were simulated past the cell's decision) and the gid of the
        first counted sample: the counted samples are numbered consecutively from it.
        """
        node = self.nodes[cell_id]
        passed = np.asarray(passed, bool)
        sizes = [b - a for a, b in ranges]
        level, inherited = node.cell.level, node.inherited
        if sum(sizes) != len(passed) or any(
            range_at(self.spec, level, inherited, a) != (a, b) for a, b in ranges
        ):
            raise ValueError(f"{cell_id} {list(ranges)[:3]}: not unit ranges of the cell")
        first = self.n_fed
        if not ranges:
            return [], first
        offsets = np.cumsum([0, *sizes])
        failed_in = np.add.reduceat(~passed, offsets[:-1]).astype(bool).tolist()
        if self.n_fed + len(passed) > len(self._buf):
            buf = np.zeros(max(self.n_fed + len(passed), 2 * len(self._buf), 64), bool)
            buf[: self.n_fed] = self._buf[: self.n_fed]
            self._buf = buf
        refined = bool(self.spec.refine.levels)
        counted = []
        for i, (start, stop) in enumerate(ranges):
            if node.decision is not None:
                counted.append(False)
                continue
            if start < node.known or start in node.pending:
                raise ValueError(f"{cell_id} [{start}, {stop}): fed already")
            end = self.n_fed + stop - start
            self._buf[self.n_fed : end] = passed[offsets[i] : offsets[i + 1]]
            node.pending[start] = (stop, np.arange(self.n_fed, end, dtype=np.int64), failed_in[i])
            self.n_fed = end
            counted.append(True)
            failed = False
            while node.known in node.pending:
                stop_, g, bad = node.pending.pop(node.known)
                node.parts.append(g)
                node.known = stop_
                failed = failed or bad
            # a failure can end a refined cell early; a grid cell always waits for all N
            force = failed and refined
            if force or node.known >= node.need:
                self._step(node, force=force)
        return counted, first

    def _step(self, node: Node, *, force: bool = False) -> None:
        """Decide ``node`` if its known prefix allows it, and its new children too."""
        todo = [(node, force)]
        while todo:
            nd, f = todo.pop()
            if nd.decision is not None or not (f or nd.known >= nd.need):
                continue
            dec = decide(self.spec, nd.cell.level, nd.inherited, self._buf[nd.gid])
            if isinstance(dec, Sample):
                nd.need = dec.upto
                continue
            nd.decision = dec
            nd.held = max(dec.used, nd.inherited)
            nd.parts = [nd.gid[: nd.held]]  # results past the decision are not part of it
            nd.known = nd.held
            nd.pending.clear()
            del self.open[nd.cell.cell_id]
            if isinstance(dec, Split):
                slots = child_slots(self.spec, nd.cell)[: nd.held]
                for i, child in enumerate(self.tree.children(nd.cell)):
                    g = nd.gid[slots == i]
                    kid = Node(child, len(g), [g], known=len(g), handed=len(g))
                    nd.children.append(kid)
                    self.nodes[child.cell_id] = kid
                    self.open[child.cell_id] = kid
                    todo.append((kid, True))

    def take(self, *, eager: bool = False) -> list[tuple[Cell, int, int]]:
        """Ranges to simulate next that were not handed out before, as (cell, start,
        stop), in tree order.

        ``eager=False``: a cell's next range only once the previous one was fed, so
        nothing is simulated past a decision; ``eager=True``: every range up to the
        cell's next decision point at once (more parallel work, some of it dropped when
        an early block fails).
        """
        out = []
        for node in sorted(self.open.values(), key=lambda n: n.cell.path):
            level, h = node.cell.level, node.inherited
            while node.handed < node.need and (eager or node.handed == node.known):
                r = range_at(self.spec, level, h, node.handed)
                if r is None:  # cannot happen: ranges tile [inherited, N)
                    raise AssertionError(f"{node.cell.cell_id}: no range at {node.handed}")
                out.append((node.cell, *r))
                node.handed = r[1]
                if not eager:
                    break
        return out

    @property
    def done(self) -> bool:
        return not self.open

    def walk(self) -> Iterator[Node]:
        return self.root.walk()

    def leaves(self) -> Iterator[Node]:
        return (n for n in self.walk() if n.leaf)
