"""A pairwise Markov random field (paper Eq. 1) and its batched, compiled form.

`FactorGraph` is the user-facing description: named nodes with a dimension, a log unary potential and an optional
initial distribution, and undirected edges with a log pairwise potential. `compile_graph` turns it into index
tensors and groups of potentials that are evaluated in one call each, so inference loops over potential *groups*
(usually one or two), never over nodes, edges or particles.

Conventions of the compiled form (V nodes, E edges, N particles):
- directed messages are numbered per edge group: the group's E_g forward messages (a -> b), then its E_g backward
  messages (b -> a); `src`, `dst` and `rev` (the opposite message) are `(2E,)` index tensors;
- message values live at the receiver's particles: `(2E, N)` log values.
"""

from __future__ import annotations

from collections.abc import Callable, Hashable
from dataclasses import dataclass, field

import torch

from runtime.errors import GraphError
from runtime.factors import Potential

InitSpec = Callable[[int, torch.Generator, torch.dtype], torch.Tensor] | tuple | None


@dataclass
class Node:
    name: Hashable
    dim: int
    log_unary: Callable
    init: InitSpec = None


@dataclass
class Edge:
    a: Hashable
    b: Hashable
    log_pairwise: Callable


class FactorGraph:
    """Nodes with log unary potentials and undirected edges with log pairwise potentials.

    >>> g = FactorGraph()
    >>> g.add_node("x1", 2, lambda x: -x.pow(2).sum(-1))
    >>> g.add_node("x2", 2, lambda x: -(x - 1).pow(2).sum(-1), init=(-3.0, 3.0))
    >>> g.add_edge("x1", "x2", lambda a, b: -(a - b).pow(2).sum(-1))
    """

    def __init__(self) -> None:
        self.nodes: dict[Hashable, Node] = {}
        self.edges: list[Edge] = []
        self._edge_keys: set[frozenset] = set()

    def add_node(self, name: Hashable, dim: int, log_unary: Callable, *, init: InitSpec = None) -> None:
        """Add a node. `init`: `(low, high)` (uniform box, scalars or `(dim,)`), `(mean, std)` via
        `("normal", mean, std)`, a callable `(n, generator, dtype) -> (n, dim)`, or None (standard normal)."""
        if name in self.nodes:
            raise GraphError(f"node {name!r} already exists")
        if isinstance(dim, bool) or not isinstance(dim, int) or dim < 1:
            raise GraphError(f"node {name!r}: dim must be a positive int, got {dim!r}")
        if not callable(log_unary):
            raise GraphError(f"node {name!r}: log_unary must be callable, got {type(log_unary).__name__}")
        self.nodes[name] = Node(name, dim, log_unary, init)

    def add_edge(self, a: Hashable, b: Hashable, log_pairwise: Callable) -> None:
        """Add an undirected edge between existing nodes `a` and `b` with `log_pairwise(x_a, x_b)`."""
        for end in (a, b):
            if end not in self.nodes:
                known = ", ".join(repr(n) for n in list(self.nodes)[:8])
                raise GraphError(f"edge ({a!r}, {b!r}): unknown node {end!r} (known nodes: {known})")
        if a == b:
            raise GraphError(f"edge ({a!r}, {b!r}): self-loops are not pairwise factors")
        key = frozenset((a, b))
        if key in self._edge_keys:
            raise GraphError(f"edge ({a!r}, {b!r}) already exists")
        if not callable(log_pairwise):
            raise GraphError(f"edge ({a!r}, {b!r}): log_pairwise must be callable")
        self._edge_keys.add(key)
        self.edges.append(Edge(a, b, log_pairwise))

    def neighbours(self, name: Hashable) -> list[Hashable]:
        out = []
        for e in self.edges:
            if e.a == name:
                out.append(e.b)
            elif e.b == name:
                out.append(e.a)
        return out

    def __repr__(self) -> str:
        return f"FactorGraph({len(self.nodes)} nodes, {len(self.edges)} edges)"


def _group_key(fn: Callable, *dims: int) -> Hashable:
    if isinstance(fn, Potential):
        return ("potential", fn.batch_key(), *dims)
    return ("callable", id(fn), *dims)


def _stacked(fns: list[Callable]) -> Callable:
    first = fns[0]
    if isinstance(first, Potential):
        return type(first).stack(fns)
    return first  # the same callable object for the whole group: it broadcasts over the leading dim


@dataclass
class UnaryGroup:
    fn: Callable
    nodes: torch.Tensor  # U (node ids)
    dim_group: int
    slots: torch.Tensor  # U (positions inside the dim group)


@dataclass
class EdgeGroup:
    fn: Callable
    a_group: int
    a_slots: torch.Tensor  # E_g
    b_group: int
    b_slots: torch.Tensor  # E_g
    offset: int  # first directed message id of this group
    size: int  # E_g


@dataclass
class CompiledGraph:
    names: list[Hashable]
    dims: list[int]
    dim_groups: list[tuple[int, torch.Tensor]]  # (dim, node ids) for each particle tensor
    node_slot: list[tuple[int, int]]  # node id -> (dim group, slot)
    unary_groups: list[UnaryGroup]
    unary_perm: torch.Tensor  # V: row of node v in the concatenated unary outputs
    edge_groups: list[EdgeGroup]
    src: torch.Tensor  # 2E
    dst: torch.Tensor  # 2E
    rev: torch.Tensor  # 2E
    num_nodes: int = field(init=False)
    num_messages: int = field(init=False)

    def __post_init__(self) -> None:
        self.num_nodes = len(self.names)
        self.num_messages = int(self.src.numel())


def compile_graph(graph: FactorGraph) -> CompiledGraph:
    """Group nodes by dimension and potentials by batch key; build the directed message index tensors."""
    if not graph.nodes:
        raise GraphError("the factor graph has no nodes")
    names = list(graph.nodes)
    index = {n: i for i, n in enumerate(names)}
    dims = [graph.nodes[n].dim for n in names]

    by_dim: dict[int, list[int]] = {}
    for i, d in enumerate(dims):
        by_dim.setdefault(d, []).append(i)
    dim_groups = []
    node_slot: list[tuple[int, int]] = [(0, 0)] * len(names)
    for gi, (d, ids) in enumerate(by_dim.items()):
        dim_groups.append((d, torch.tensor(ids, dtype=torch.long)))
        for slot, i in enumerate(ids):
            node_slot[i] = (gi, slot)

    by_unary: dict[Hashable, list[int]] = {}
    for i, n in enumerate(names):
        by_unary.setdefault(_group_key(graph.nodes[n].log_unary, dims[i]), []).append(i)
    unary_groups = []
    order: list[int] = []
    for ids in by_unary.values():
        fns = [graph.nodes[names[i]].log_unary for i in ids]
        gi = node_slot[ids[0]][0]
        unary_groups.append(
            UnaryGroup(
                _stacked(fns),
                torch.tensor(ids, dtype=torch.long),
                gi,
                torch.tensor([node_slot[i][1] for i in ids], dtype=torch.long),
            )
        )
        order.extend(ids)
    unary_perm = torch.empty(len(names), dtype=torch.long)
    unary_perm[torch.tensor(order, dtype=torch.long)] = torch.arange(len(names))

    by_edge: dict[Hashable, list[Edge]] = {}
    for e in graph.edges:
        key = _group_key(e.log_pairwise, dims[index[e.a]], dims[index[e.b]])
        by_edge.setdefault(key, []).append(e)
    edge_groups = []
    src: list[int] = []
    dst: list[int] = []
    offset = 0
    for edges in by_edge.values():
        ea = [index[e.a] for e in edges]
        eb = [index[e.b] for e in edges]
        edge_groups.append(
            EdgeGroup(
                _stacked([e.log_pairwise for e in edges]),
                node_slot[ea[0]][0],
                torch.tensor([node_slot[i][1] for i in ea], dtype=torch.long),
                node_slot[eb[0]][0],
                torch.tensor([node_slot[i][1] for i in eb], dtype=torch.long),
                offset,
                len(edges),
            )
        )
        src += ea + eb
        dst += eb + ea
        offset += 2 * len(edges)
    m = len(src)
    rev = [0] * m
    for g in edge_groups:
        for k in range(g.size):
            fwd, bwd = g.offset + k, g.offset + g.size + k
            rev[fwd], rev[bwd] = bwd, fwd
    return CompiledGraph(
        names=names,
        dims=dims,
        dim_groups=dim_groups,
        node_slot=node_slot,
        unary_groups=unary_groups,
        unary_perm=unary_perm,
        edge_groups=edge_groups,
        src=torch.tensor(src, dtype=torch.long),
        dst=torch.tensor(dst, dtype=torch.long),
        rev=torch.tensor(rev, dtype=torch.long),
    )
