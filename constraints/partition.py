"""Estimated DLA/GPU partition under GPU fallback: DLA subgraphs (loadables) and transitions.

TensorRT groups DLA layers into subgraphs that must not depend on each other through a GPU
layer (that would be a cycle between engines). The estimate gives each node a level: the
largest number of GPU nodes on any path from the graph inputs to it. DLA nodes joined by an
edge are merged when they share a level (no GPU node can sit between them) and a DLA batch
size (a different batch size starts a new DLA graph [D1]). The result is a valid, acyclic
split; TensorRT may merge differently, so the count is an estimate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from constraints.graph import GraphIndex, known_dims
from constraints.report import PartitionSummary, Subgraph


@dataclass
class Partition:
    subgraphs: list[list[int]] = field(default_factory=list)
    transitions: int = 0
    dla_nodes: int = 0
    gpu_nodes: int = 0

    @property
    def dla_share(self) -> float:
        total = self.dla_nodes + self.gpu_nodes
        return self.dla_nodes / total if total else 0.0

    def summary(self, index: GraphIndex) -> PartitionSummary:
        """The typed record of this partition for the lint summary."""
        return PartitionSummary(
            dla_subgraphs=len(self.subgraphs), transitions=self.transitions, dla_nodes=self.dla_nodes,
            gpu_nodes=self.gpu_nodes, dla_share=round(self.dla_share, 4),
            subgraphs=tuple(Subgraph(nodes=len(members), first=index.names[members[0]],
                                     last=index.names[members[-1]]) for members in self.subgraphs),
        )


def _batch(index: GraphIndex, i: int) -> int | None:
    for name in index.nodes[i].output:
        shape = index.tensor(name).shape if name else None
        if shape is None or len(shape) < 3:
            continue
        lead = known_dims(shape[:-3])
        if lead is not None:
            return math.prod(lead)
    return None


def estimate_partition(index: GraphIndex, placement: list[str]) -> Partition:
    """Group DLA-placed nodes into subgraphs; count crossings between DLA subgraphs and GPU."""
    parent = list(range(len(index.nodes)))

    def find(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    on_dla = {i for i, p in enumerate(placement) if p in ("dla", "passthrough") and i not in index.cyclic}
    level = [0] * len(index.nodes)
    batch = {i: _batch(index, i) for i in on_dla}
    for i in index.order:
        node = index.nodes[i]
        parents = {index.producer[t] for t in node.input if t in index.producer}
        parents.discard(i)
        for p in parents:
            level[i] = max(level[i], level[p] + (1 if placement[p] == "gpu" else 0))
        if i not in on_dla:
            continue
        for p in parents:
            if p in on_dla and level[p] == level[i] and (batch[p] == batch[i] or None in (batch[p], batch[i])):
                ra, rb = find(p), find(i)
                if ra != rb:
                    parent[max(ra, rb)] = min(ra, rb)
    groups: dict[int, list[int]] = {}
    for i in index.order:
        if i in on_dla:
            groups.setdefault(find(i), []).append(i)
    subgraphs = [members for members in groups.values() if any(placement[m] == "dla" for m in members)]
    side: dict[int, str] = {}
    for k, members in enumerate(subgraphs):
        for m in members:
            side[m] = f"dla{k}"
    for i, where in enumerate(placement):
        if where == "gpu" or (where == "passthrough" and i not in side):
            side[i] = "gpu"
    crossings: set[tuple[str, str]] = set()
    for i, node in enumerate(index.nodes):
        if i not in side:
            continue
        for t in node.output:
            for c in index.consumers.get(t, []) if t else []:
                if c in side and side[c] != side[i]:
                    crossings.add((t, side[c]))
    return Partition(
        subgraphs=subgraphs, transitions=len(crossings),
        dla_nodes=sum(1 for p in placement if p == "dla"),
        gpu_nodes=sum(1 for p in placement if p == "gpu"),
    )
