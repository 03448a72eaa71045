"""What a refined job's persisted results call for: units to add, and units to skip.

The aggregator keeps one :class:`JobGrowth` per refined job it holds results of. It feeds
each persisted unit's pass/fail to the refinement tree of its grid cell × fidelity ×
controller (:class:`~bpicert.shared.mc.refine.MapTree`) and collects

- the units the trees want next, *eagerly*: every range up to a cell's next decision
  point at once (a probe; once it passed, the whole body), so the cluster has parallel
  work, and a cell's children as soon as it is decided — no barrier between levels;
- the units that a decision made unnecessary: ranges handed out past the prefix the
  decision used (a body block with a failure splits the cell; the blocks after it are
  not needed), skipped so that nobody computes them (a result that arrives anyway is
  dropped by the merge, docs/statistics.md §7);
- once every tree is decided, the job's LMI units (one per distinct problem of the
  leaves, :func:`~bpicert.shared.mc.work.lmi_units`).

It is a pure function of the results fed: the decisions depend only on prefixes of each
cell's sequence (docs/statistics.md §7), so the cells, the units wanted and the units
skipped are the same whatever the order of the results; a restarted aggregator that
feeds its log again asks for the same units, which the coordinator already has
(adding a known unit and skipping a finished one are no-ops). Every unit handed out is
added before it can be skipped, so the coordinator always knows what it is told to skip.

Cost per fed unit: parsing its id, feeding its range (proportional to the range), and
the cells that unit decided — never a scan of the trees or of the results so far; the
LMI units are planned once, in time proportional to the leaves.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from numpy.typing import NDArray

    from bpicert.shared.mc.refine import MapTree, Node
    from bpicert.shared.mc.spec import JobSpec
    from bpicert.shared.mc.work import Unit

__all__ = ["JobGrowth"]

Key = tuple[int, str, str]


class JobGrowth:
    """The refinement of one job, driven by its persisted results (module docstring)."""

    def __init__(self, spec: JobSpec) -> None:
        from bpicert.shared.mc.work import job_trees

        self.spec = spec
        self.trees: dict[Key, MapTree] = job_trees(spec)
        for tree in self.trees.values():
            tree.take(eager=True)  # the probes: planned at submit (first_units)
        self._done: set[Key] = {k for k, t in self.trees.items() if t.done}
        self.lmi_planned = False
        #: cells created so far (the grid cells of every map, then their children)
        self.cells = len(self.trees)
        self._add: dict[str, Unit] = {}
        self._skip: dict[str, None] = {}
        # results of cells not created yet (cannot happen when results are fed in the
        # order they were persisted; kept so that any order gives the same trees)
        self._orphans: dict[tuple[Key, str], list[tuple[Unit, NDArray[np.bool_]]]] = {}

    def needs_rows(self, unit_id: str) -> bool:
        """Whether :meth:`feed` needs this unit's pass/fail (a sim unit), O(1)."""
        from bpicert.shared.mc.work import unit_of

        return unit_of(self.spec, unit_id).kind == "sim"

    def feed(self, unit_id: str, passed: NDArray[np.bool_] | None) -> None:
        """One persisted unit's result: ``passed`` (shape ``(n_samples,)``) for a sim
        unit, None for an LMI unit. A unit fed twice is the caller's bug (ValueError)."""
        from bpicert.shared.mc.work import unit_of

        unit = unit_of(self.spec, unit_id)
        if unit.kind != "sim":
            return
        if passed is None:
            raise ValueError(f"{unit_id}: a sim unit needs its pass/fail")
        key = (unit.cell, unit.fidelity, unit.controller)
        tree = self.trees[key]
        node = tree.nodes.get(unit.cell_id)
        if node is None:
            self._orphans.setdefault((key, unit.cell_id), []).append((unit, passed))
            return
        self._feed(key, tree, node, unit, passed)
        if tree.done and key not in self._done:
            self._done.add(key)
            if len(self._done) == len(self.trees):
                self._plan_lmi()

    def _feed(self, key: Key, tree: MapTree, node: Node, unit: Unit, passed: NDArray) -> None:
        was_open = node.decision is None
        tree.feed(unit.cell_id, unit.start, unit.stop, np.asarray(passed, bool))
        if not was_open:
            return  # simulated past the cell's decision: changes nothing
        todo = [node]
        while todo:
            nd = todo.pop()
            if nd.decision is None:
                self._hand(key, nd)
                continue
            self._skip_past(key, nd)
            self.cells += len(nd.children)
            for kid in nd.children:
                todo.append(kid)
                for u, p in self._orphans.pop((key, kid.cell.cell_id), ()):
                    self._feed(key, tree, kid, u, p)

    def _hand(self, key: Key, nd: Node) -> None:
        """The open cell's ranges up to its next decision point not handed out yet (what
        ``MapTree.take(eager=True)`` hands, for this one cell)."""
        from bpicert.shared.mc.refine import range_at
        from bpicert.shared.mc.work import sim_unit

        _, fid, ctrl = key
        while nd.handed < nd.need:
            r = range_at(self.spec, nd.cell.level, nd.inherited, nd.handed)
            if r is None:  # cannot happen: ranges tile [inherited, N)
                raise AssertionError(f"{nd.cell.cell_id}: no range at {nd.handed}")
            unit = sim_unit(self.spec, nd.cell, fid, ctrl, *r)
            self._add[unit.unit_id] = unit
            nd.handed = r[1]

    def _skip_past(self, key: Key, nd: Node) -> None:
        """Ranges of a cell just decided that were handed out past what it holds."""
        from bpicert.shared.mc.refine import range_at
        from bpicert.shared.mc.work import sim_unit

        _, fid, ctrl = key
        at = nd.held
        while at < nd.handed:
            r = range_at(self.spec, nd.cell.level, nd.inherited, at)
            if r is None:
                raise AssertionError(f"{nd.cell.cell_id}: no range at {at}")
            uid = sim_unit(self.spec, nd.cell, fid, ctrl, *r).unit_id
            # handed out and not announced yet: never announce it
            if self._add.pop(uid, None) is None:
                self._skip[uid] = None
            at = r[1]

    def _plan_lmi(self) -> None:
        from bpicert.shared.mc.work import lmi_units

        self.lmi_planned = True
        for _, unit in lmi_units(self.spec, self.trees):
            self._add[unit.unit_id] = unit

    @property
    def done(self) -> bool:
        """Every tree is decided (the LMI units are then planned)."""
        return self.lmi_planned

    def drain(self) -> tuple[list[Unit], list[str]]:
        """The units to add and the unit ids to skip collected since the last call."""
        add, skip = list(self._add.values()), list(self._skip)
        self._add.clear()
        self._skip.clear()
        return add, skip
