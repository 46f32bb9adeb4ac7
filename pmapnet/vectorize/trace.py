"""Ordering centre-line pixels into polylines along the direction head (P-MapNet's ``connect_by_direction``
idea, made deterministic and whole-sample vectorised).

P-MapNet walks from a random pixel of an instance, 7 px at a time, to the pixel nearest to where the
direction head points, in both directions. Here all centre-line pixels of a sample form one graph:

1. links between pixels of the same instance: every 8-neighbour pair, plus *bridges* up to
   ``connect_px`` long that lie within ``max_turn_deg`` of the direction head's orientation at both ends
   (where the head is confident, background probability < 0.5): a gap in a line is jumped only where the
   head says the line goes on. A link costs its length × (1 + its mean misalignment |sin| with the head).
2. the minimum spanning tree of that graph (scipy); each tree is one *piece* of one instance — an
   instance that is in several pieces (a line clipped by the patch into two, or broken by more than
   ``connect_px``) gives several polylines, none lost;
3. per piece, its longest path (the tree's diameter, by two shortest-path sweeps): the polyline;
4. side branches at least ``branch_min_px`` long (a T-junction) become polylines of their own, joined to
   the line they leave; a piece whose two ends are linked (a ring, cut by the tree) is closed;
5. polylines shorter than ``min_length_px`` are dropped, the rest simplified (Douglas-Peucker,
   ``simplify_px``; shapely) and oriented to start at their rear-most end (smaller x, then smaller y):
   the direction head gives an orientation, not a sense of travel.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..config.vectorize import VectorizeConfig


@dataclass(frozen=True)
class Traced:
    """Polylines of a sample in pixel coordinates: ``lines`` list of (K, 2) float arrays (column, row),
    ``instance`` (L,) the instance id of each, ``piece`` (L,) the index of its piece (lines from the same
    tree share it), ``branch`` (L,) whether it is a side branch, and ``node_piece`` (n,) the piece of
    every centre-line pixel (-1: in a dropped piece)."""

    lines: list[np.ndarray]
    instance: np.ndarray
    piece: np.ndarray
    branch: np.ndarray
    node_piece: np.ndarray


#: an end this close to the patch's edge (pixels) is where the patch cut the line (thinning leaves a
#: line's end about half a line width short of the edge, but a cut line's piece ends at the edge)
BORDER_PX = 2

#: how many rounds of side branches are taken at most (each round takes one per piece)
MAX_BRANCH_ROUNDS = 8


def _instance_space(points: np.ndarray, instance: np.ndarray, reach: float) -> np.ndarray:
    """(n, 3) coordinates in which pixels of different instances are farther apart than ``reach``."""
    return np.column_stack([points, instance.astype(np.float64) * (4.0 * reach + 16.0)])


def _links(
    points: np.ndarray, instance: np.ndarray, theta: np.ndarray, conf: np.ndarray, cfg: VectorizeConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(i, j, length, cost) of the candidate links (step 1 of the module docstring)."""
    from scipy.spatial import cKDTree

    # an unbalanced tree (sliding-midpoint splits) builds and queries ~20% faster here; the same pairs
    tree = cKDTree(_instance_space(points, instance, cfg.connect_px), balanced_tree=False)
    pairs = tree.query_pairs(cfg.connect_px, output_type="ndarray")
    if pairs.size == 0:
        empty = np.zeros(0)
        return empty.astype(np.int64), empty.astype(np.int64), empty, empty
    i, j = pairs[:, 0], pairs[:, 1]
    x, y = np.ascontiguousarray(points[:, 0]), np.ascontiguousarray(points[:, 1])  # 1-D gathers are faster
    dx, dy = x[j] - x[i], y[j] - y[i]
    length = np.hypot(dx, dy)
    angle = np.arctan2(dy, dx)
    mis_i = np.abs(np.sin(angle - theta[i]))
    mis_j = np.abs(np.sin(angle - theta[j]))
    limit = np.sin(np.deg2rad(cfg.max_turn_deg))
    confident = (conf[i] >= 0.5) & (conf[j] >= 0.5)
    ok = (length < 1.5) | (confident & (mis_i <= limit) & (mis_j <= limit))
    cost = length * (1.0 + 0.5 * (mis_i * conf[i] + mis_j * conf[j]))
    return i[ok], j[ok], length[ok], cost[ok]


def _csr(i: np.ndarray, j: np.ndarray, value: np.ndarray, n: int) -> Any:
    """The (n, n) CSR matrix of ``value`` at the distinct (i, j), columns sorted in each row: what
    ``coo_matrix(...).tocsr()`` gives, built directly (scipy's conversion and duplicate check cost more
    than the sort on a few thousand links)."""
    from scipy.sparse import csr_matrix

    # lexicographic order by two stable sorts; 16-bit keys get numpy's radix sort (~8x faster than int64)
    small = n < 2**15
    order = np.argsort(j.astype(np.int16) if small else j, kind="stable")
    by_row = i[order]
    order = order[np.argsort(by_row.astype(np.int16) if small else by_row, kind="stable")]
    indptr = np.r_[0, np.cumsum(np.bincount(i, minlength=n))].astype(np.int32)
    return csr_matrix((value[order], j[order].astype(np.int32), indptr), shape=(n, n))


def _farthest(dist: np.ndarray, piece: np.ndarray, n_pieces: int) -> np.ndarray:
    """Per piece, the node of largest finite ``dist`` (-1 where none is finite; ties: the last node).
    Per-piece maxima by ``np.maximum.at`` (a sort by piece and distance is ~3x slower)."""
    finite = np.isfinite(dist)
    key = np.where(finite, dist, -1.0)
    best = np.full(n_pieces, -np.inf)
    np.maximum.at(best, piece, key)
    at_best = np.flatnonzero(key == best[piece])
    last = np.full(n_pieces, -1, np.int64)
    np.maximum.at(last, piece[at_best], at_best)
    found = last >= 0
    return np.where(found & finite[np.where(found, last, 0)], last, -1)


def _paths(tree: Any, source_dist: np.ndarray, tips: np.ndarray, piece: np.ndarray) -> list[np.ndarray]:
    """For each tip (at most one per piece), the tree path from it to the nearest source node (the sources
    are those of ``source_dist``, the distances to them), as node indices from the tip on. Vectorised: in a
    tree the path's nodes are exactly those whose distances to both ends add up to the tip's distance,
    and they are in the order of their distance from the tip. ``tree``: CSR, each link stored both ways."""
    from scipy.sparse.csgraph import dijkstra

    if tips.size == 0:
        return []
    tip_dist = dijkstra(tree, directed=True, indices=tips, min_only=True)
    length = np.full(int(piece.max()) + 1, np.nan)
    length[piece[tips]] = source_dist[tips]
    total = length[piece]
    on = np.isfinite(tip_dist) & (np.abs(source_dist + tip_dist - total) <= 1e-6 * np.maximum(total, 1.0))
    nodes = np.flatnonzero(on)
    nodes = nodes[np.lexsort((tip_dist[nodes], piece[nodes]))]
    groups = np.split(nodes, np.flatnonzero(np.diff(piece[nodes])) + 1)
    by_piece = {int(piece[g[0]]): g for g in groups if g.size}
    return [by_piece[int(piece[t])] for t in tips.tolist()]


def trace(
    points: np.ndarray, instance: np.ndarray, theta: np.ndarray, conf: np.ndarray, cfg: VectorizeConfig
) -> Traced:
    """Polylines (pixel coordinates) of centre-line pixels ``points`` (n, 2) (column, row) of instances
    ``instance`` (n,), with the direction head's orientation ``theta`` (n,) radians and confidence
    ``conf`` (n,) there (see the module docstring)."""
    from scipy.sparse.csgraph import connected_components, dijkstra, minimum_spanning_tree

    n = points.shape[0]
    none = Traced([], np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, bool), np.full(n, -1, np.int64))
    if n < 2:
        return none
    i, j, _, cost = _links(points, instance, theta, conf, cfg)
    graph = _csr(i, j, cost, n)  # i < j: each link once
    mst = minimum_spanning_tree(graph)
    # the tree's links with their lengths, stored both ways: the shortest-path sweeps then run on it as a
    # directed graph (scipy transposes an undirected one at every call)
    row = np.repeat(np.arange(n), np.diff(mst.indptr))
    d = points[mst.indices] - points[row]
    length = np.hypot(d[:, 0], d[:, 1])
    tree = _csr(np.r_[row, mst.indices], np.r_[mst.indices, row], np.r_[length, length], n)
    n_pieces, piece = connected_components(tree, directed=False)
    seeds = np.full(n_pieces, n, np.int64)  # each piece's first node (np.unique's return_index, unsorted)
    np.minimum.at(seeds, piece, np.arange(n))
    dist = dijkstra(tree, directed=True, indices=seeds, min_only=True)
    start = _farthest(dist, piece, n_pieces)
    dist = dijkstra(tree, directed=True, indices=start, min_only=True)
    end = _farthest(dist, piece, n_pieces)
    kept = dist[end] >= max(cfg.min_length_px, 1e-9)  # a lone pixel is no line
    lines: list[np.ndarray] = []
    owner: list[int] = []
    tips = end[kept]
    for p, path in zip(np.flatnonzero(kept).tolist(), _paths(tree, dist, tips, piece)):
        a, b = int(path[-1]), int(path[0])
        if dist[b] >= 3 * cfg.connect_px and _has(graph, a, b):
            path = np.append(path, a)  # a ring: the tree cut one of its links
        lines.append(path)
        owner.append(p)
    on_line = np.zeros(n, bool)
    for path in lines:
        on_line[path] = True
    node_piece = np.where(kept[piece], piece, -1)
    n_main = len(lines)
    if cfg.branch_min_px > 0 and lines:
        for _ in range(MAX_BRANCH_ROUNDS):
            dist = dijkstra(tree, directed=True, indices=np.flatnonzero(on_line), min_only=True)
            tip = _farthest(np.where(node_piece >= 0, dist, np.inf), piece, n_pieces)
            tip = tip[tip >= 0]
            tip = tip[dist[tip] >= cfg.branch_min_px]
            if tip.size == 0:
                break
            for t, path in zip(tip.tolist(), _paths(tree, dist, tip, piece)):  # each ends on the line it leaves
                lines.append(path)
                owner.append(int(piece[t]))
                on_line[path] = True
    out = [points[path] for path in lines]
    branch = np.arange(len(lines)) >= n_main
    ids = instance[[int(path[0]) for path in lines]].astype(np.int64)
    return Traced(out, ids, np.array(owner, np.int64), branch, node_piece)


def join_pieces(
    lines: list[np.ndarray],
    instance: np.ndarray,
    weight: np.ndarray,
    branch: np.ndarray,
    scores: np.ndarray,
    shape: tuple[int, int],
    cfg: VectorizeConfig,
    bridgeable: Any = None,
) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
    """Join the pieces of one instance across gaps inside the patch: the main lines of an instance are
    chained, nearest facing ends first, while the gap is at most ``join_px`` and neither end lies on the
    patch border (within :data:`BORDER_PX` of its edge: there the patch cut the line, and MapTR's and P-MapNet's
    ground truth has one element per part). A chain whose two free ends are then within ``join_px`` of
    each other (and of half its length) is closed: a ped crossing's outline whose short sides were
    hidden under a boundary. Gaps like these come from another class covering the line in the arg-max
    (a divider cut by every crossing it passes). Returns (lines, instance, score): a chain's score is
    the length-weighted mean of its pieces' ``scores``; ``weight`` are the lengths; branches stay as they
    are."""
    h, w = shape

    def on_border(line: np.ndarray, end: int) -> bool:
        """Whether ``line``'s end (0 or -1) is where the patch cut it: within BORDER_PX of an edge and
        heading out through it (a line running along the edge is not cut there)."""
        # on Python floats: numpy's per-call overhead on two points is most of the time
        q = line[min(3, len(line) - 1)] if end == 0 else line[max(len(line) - 4, 0)]
        (p0, p1), (q0, q1) = line[end].tolist(), q.tolist()
        d0, d1 = p0 - q0, p1 - q1
        norm = math.hypot(d0, d1)
        u0, u1 = (d0 / norm, d1 / norm) if norm > 0 else (math.nan, math.nan)
        out = [(p0 < BORDER_PX, -u0), (p1 < BORDER_PX, -u1), (p0 > w - 1 - BORDER_PX, u0),
               (p1 > h - 1 - BORDER_PX, u1)]  # fmt: skip
        return any(near and not (heading < 0.3) for near, heading in out)

    out_lines: list[np.ndarray] = []
    out_inst: list[int] = []
    out_score: list[float] = []
    order = np.lexsort((branch, instance))
    groups = np.split(order, np.flatnonzero(np.diff(instance[order])) + 1) if order.size else []
    for group in groups:
        mains = [k for k in group.tolist() if not branch[k]]
        for chain in _chains([lines[k] for k in mains], cfg.join_px, on_border, bridgeable):
            length = sum(float(weight[mains[m]]) for m in chain.members)
            mass = sum(float(scores[mains[m]] * weight[mains[m]]) for m in chain.members)
            out_lines.append(chain.line)
            out_inst.append(int(instance[group[0]]))
            out_score.append(mass / length if length > 0 else float(scores[mains[chain.members[0]]]))
        for k in group.tolist():
            if branch[k]:
                out_lines.append(lines[k])
                out_inst.append(int(instance[k]))
                out_score.append(float(scores[k]))
    return (
        [_oriented(line) for line in out_lines],
        np.array(out_inst, np.int64),
        np.array(out_score, np.float64),
    )


@dataclass
class _Chain:
    line: np.ndarray
    members: list[int]


def _chains(pieces: list[np.ndarray], join_px: float, on_border: Any, bridgeable: Any = None) -> list[_Chain]:
    """Chain the ``pieces`` of one instance (see :func:`join_pieces`): end pairs closer than ``join_px``
    (or that ``bridgeable`` allows), off the border, nearest first, each end used once, no cycle; then
    close a chain whose free ends meet."""
    k = len(pieces)
    if join_px <= 0 or (k < 2 and bridgeable is None):
        return [_Chain(p, [m]) for m, p in enumerate(pieces)]
    if k == 1:  # one piece: only whether it closes into a ring
        return [_Chain(_closed(pieces[0], join_px, on_border, bridgeable, 1), [0])]
    ends = np.array([[p[0], p[-1]] for p in pieces]).reshape(-1, 2)  # end 2m: start of piece m, 2m+1: its end
    free = np.array([not on_border(p, end) for p in pieces for end in (0, -1)])
    gap = np.hypot(*(ends[:, None] - ends[None]).transpose(2, 0, 1))
    candidate = np.triu(
        free[:, None] & free[None] & ((np.arange(2 * k)[:, None] // 2) != (np.arange(2 * k)[None] // 2)), 1
    )
    near = candidate & (gap <= join_px)
    if bridgeable is not None:
        ia, ib = np.nonzero(candidate & ~near)
        if ia.size:
            ok = bridgeable(ends[ia], ends[ib])
            near[ia[ok], ib[ok]] = True
    a, b = np.nonzero(near)
    link = np.full(2 * k, -1, np.int64)
    root = list(range(k))

    def find(m: int) -> int:
        while root[m] != m:
            root[m] = root[root[m]]
            m = root[m]
        return m

    for t in np.argsort(gap[a, b], kind="stable").tolist():
        ea, eb = int(a[t]), int(b[t])
        if link[ea] < 0 and link[eb] < 0 and find(ea // 2) != find(eb // 2):
            link[ea], link[eb] = eb, ea
            root[find(ea // 2)] = find(eb // 2)
    chains: list[_Chain] = []
    seen = np.zeros(k, bool)
    for start in range(2 * k):  # walk from every free chain end
        if seen[start // 2] or link[start] >= 0:
            continue
        parts, members, end = [], [], start
        while True:
            m = end // 2
            seen[m] = True
            members.append(m)
            parts.append(pieces[m] if end % 2 == 0 else pieces[m][::-1])
            other = end ^ 1
            if link[other] < 0:
                break
            end = int(link[other])
        chains.append(_Chain(_closed(np.concatenate(parts), join_px, on_border, bridgeable, len(members)), members))
    return chains


def _closed(line: np.ndarray, join_px: float, on_border: Any, bridgeable: Any, members: int) -> np.ndarray:
    """``line`` (a chain of ``members`` pieces) closed into a ring when its free ends meet: within
    ``join_px`` (a chain of several pieces) or across a gap ``bridgeable`` allows, at most half its
    length apart, neither on the patch border."""
    if len(line) < 3 or line[0].tolist() == line[-1].tolist():  # a ring already (np.array_equal, faster)
        return line
    closing = float(np.hypot(*(line[0] - line[-1])))
    step = line[1:] - line[:-1]  # np.diff's overhead is most of the time on a few dozen points
    if closing > 0.5 * float(np.hypot(step[:, 0], step[:, 1]).sum()) or on_border(line, 0) or on_border(line, -1):
        return line
    meets = closing <= join_px and members > 1
    if not meets and bridgeable is not None:
        meets = bool(bridgeable(line[:1], line[-1:])[0])
    return np.concatenate([line, line[:1]]) if meets else line


def _has(graph: Any, a: int, b: int) -> bool:
    """Whether the CSR ``graph`` of the links (each once, from the smaller node, columns sorted) links
    ``a`` and ``b``."""
    lo, hi = min(a, b), max(a, b)
    row = graph.indices[graph.indptr[lo] : graph.indptr[lo + 1]]
    k = int(np.searchsorted(row, hi))
    return k < row.size and int(row[k]) == hi


def _oriented(line: np.ndarray) -> np.ndarray:
    """``line`` starting at its rear-most end (smaller column, then smaller row); rings as they are."""
    first, last = line[0], line[-1]
    if (last[0], last[1]) < (first[0], first[1]):
        return line[::-1].copy()
    return line


def simplify(lines: list[np.ndarray], tolerance: float) -> list[np.ndarray]:
    """Douglas-Peucker (shapely, topology not preserved: a line may not cross itself anyway) of every
    line at once; ``tolerance`` 0 returns them unchanged."""
    if tolerance <= 0 or not lines:
        return lines
    import shapely

    counts = np.array([len(line) for line in lines])
    geoms = shapely.linestrings(np.concatenate(lines), indices=np.repeat(np.arange(len(lines)), counts))
    simple = shapely.simplify(geoms, tolerance, preserve_topology=False)
    coords, index = shapely.get_coordinates(simple, return_index=True)
    splits = np.flatnonzero(np.diff(index)) + 1
    return np.split(coords, splits)
