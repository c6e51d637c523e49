"""Deterministic isotropic remeshing (Botsch & Kobbelt 2004, "A remeshing approach to multiresolution modeling").

Why our own: pymeshlab's ``meshing_isotropic_explicit_remeshing`` returns one of two different meshes for the same
input depending on the process (PyMeshLab issue #323), which breaks seeded bit-identical reruns. Here every step
visits edges and vertices in index order or a stable sort, keeps adjacency in Python lists (sets only answer
membership), sums with ``np.bincount`` (one fixed order) and finds closest points exactly in float64 with a
single-threaded k-d tree, ties to the lowest index, so the same input gives the same bytes in every process,
whatever the hash seed or thread count.

Per iteration, with target length L: split edges longer than 4/3 L, collapse edges shorter than 4/5 L, flip edges
towards valence 6 (4 on the boundary), relax vertices tangentially, project them back onto the input surface.
Feature edges (the boundary, and creases where the faces meet at more than 30°, pymeshlab's default feature angle)
are kept as lines: their vertices only collapse along them and stay put in the relaxation, and they are never
flipped, so thin parts and sharp rims keep their shape.
"""
from __future__ import annotations

import math

import numpy as np

from ..errors import UserError
from .mesh2gaussians import select_faces

COS_FEATURE = math.sqrt(3) / 2
"""cos 30°: faces meeting at a larger angle make a crease, and a feature line turning by more than it at a vertex
makes a corner there, which is never collapsed."""


def isotropic_remesh(vertices: np.ndarray, faces: np.ndarray, edge: float,
                     iterations: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """The mesh ``vertices`` [V, 3], ``faces`` [F, 3] remeshed to edges of length ``edge`` (world units).

    Open and closed meshes, several components: boundary vertices stay on the input boundary (corners kept),
    creases stay creases, vertices at non-manifold edges or pinched fans stay where they are, and no component
    vanishes. Faces that repeat an index or another face's vertices, and vertices no face uses, are not surface
    and are dropped. Returns vertices float64 [V', 3] and faces int64 [F', 3], oriented like the input.
    """
    if not (math.isfinite(edge) and edge > 0):
        raise UserError(f"the remeshing edge length must be a positive number, not {edge}")
    v, f = _clean(vertices, faces)
    lo, hi = 0.8 * edge, 4 / 3 * edge
    surface = _Surface(v, f)
    for _ in range(iterations):
        v, f = _split_long(v, f, hi)
        boundary, feature, locked, sharp = _classify(v, f)
        mesh = _Mesh(v, f, 1e-10 * edge * edge, sharp)
        _collapse_short(mesh, lo, hi, feature, locked)
        _flip_to_valence(mesh, boundary, locked)
        v, f, keep = mesh.arrays()
        boundary, feature, locked = boundary[keep], feature[keep], locked[keep]
        v = _relax(v, f, feature | locked)
        v = surface.project(v, boundary, locked)
    return v, f


def _clean(vertices, faces) -> tuple[np.ndarray, np.ndarray]:
    """float64/int64 copies without faces that repeat an index or another face, and without unused vertices."""
    v, f = np.array(vertices, np.float64), np.array(faces, np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise UserError(f"remeshing needs vertices [V, 3] and faces [F, 3], not {v.shape} and {f.shape}")
    if not np.isfinite(v).all():
        raise UserError("remeshing needs finite vertex coordinates")
    if len(f) and (f.min() < 0 or f.max() >= len(v)):
        raise UserError(f"a face refers to vertex {f.min() if f.min() < 0 else f.max()} of {len(v)}")
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])]
    f = f[np.sort(np.unique(np.sort(f, 1), axis=0, return_index=True)[1])]
    if len(f) == 0:
        raise UserError("nothing to remesh: the mesh has no triangle")
    return select_faces(v, f, np.ones(len(f), bool))


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot product over the last axis of length 3, summed in one fixed order."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def _sq(a: np.ndarray) -> np.ndarray:
    return _dot(a, a)


def _edges(f: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unique edges [E, 2] (low index first, sorted), the edge of each face side [F, 3] (side k runs from corner k
    to corner k+1) and the number of faces on each edge [E]."""
    sides = np.sort(np.stack([f, np.roll(f, -1, 1)], 2).reshape(-1, 2), 1)
    n = int(f.max()) + 1
    keys, inverse, count = np.unique(sides[:, 0] * n + sides[:, 1], return_inverse=True, return_counts=True)
    return np.c_[keys // n, keys % n], inverse.reshape(-1, 3), count


def _two_face_edges(side: np.ndarray, count: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The edges on exactly two faces (indices into :func:`_edges`' edges) and, for each, its two face sides
    (3·face + k), in face order."""
    by_edge = np.argsort(side.ravel(), kind="stable")
    start = np.r_[0, np.cumsum(count)[:-1]]
    pair = np.flatnonzero(count == 2)
    return pair, by_edge[start[pair]], by_edge[start[pair] + 1]


_ROLL = np.array([0, 0, 1, 0, 2, 2, 1, 0])
"""For the bit pattern of a face's long sides (bit k: side k), the rotation that puts them first (100, 110, 111)."""


def _split_long(v: np.ndarray, f: np.ndarray, hi: float) -> tuple[np.ndarray, np.ndarray]:
    """Splits every edge longer than ``hi`` at its midpoint, all of them at once, until none is left.

    A face with one long side becomes two faces, with two sides three (the quad left over cut along its shorter
    diagonal), with three sides four. Splitting all at once leaves no order to choose; each face's children take
    its place in the face list.
    """
    while True:
        edges, side, _ = _edges(f)
        long = np.sqrt(_sq(v[edges[:, 0]] - v[edges[:, 1]])) > hi
        if not long.any():
            return v, f
        mid = np.full(len(edges), -1)
        mid[long] = len(v) + np.arange(long.sum())
        v = np.r_[v, (v[edges[long, 0]] + v[edges[long, 1]]) / 2]
        marked = long[side]
        roll = (np.arange(3) + _ROLL[marked @ [1, 2, 4]][:, None]) % 3
        rows = np.arange(len(f))[:, None]
        v0, v1, v2 = f[rows, roll].T
        m0, m1, m2 = mid[side[rows, roll]].T
        count = marked.sum(1)
        kids = np.full((len(f), 4, 3), -1)
        kids[count == 0, 0] = f[count == 0]
        one = count == 1
        kids[one, 0], kids[one, 1] = np.c_[v0, m0, v2][one], np.c_[m0, v1, v2][one]
        two = count == 2
        cut_v0 = _sq(v[v0] - v[np.maximum(m1, 0)]) <= _sq(v[np.maximum(m0, 0)] - v[v2])
        a, b = two & cut_v0, two & ~cut_v0
        kids[two, 0] = np.c_[m0, v1, m1][two]
        kids[a, 1], kids[a, 2] = np.c_[v0, m0, m1][a], np.c_[v0, m1, v2][a]
        kids[b, 1], kids[b, 2] = np.c_[v0, m0, v2][b], np.c_[m0, m1, v2][b]
        three = count == 3
        for k, kid in enumerate((np.c_[v0, m0, m2], np.c_[m0, v1, m1], np.c_[m2, m1, v2], np.c_[m0, m1, m2])):
            kids[three, k] = kid[three]
        f = kids[kids[:, :, 0] >= 0]


def _classify(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``boundary`` [V]: the vertex is on an edge of one face. ``sharp`` [S, 2]: the feature edges, boundary edges
    and creases. ``feature`` [V]: the vertex is on one. ``locked`` [V]: its faces are not one disk or half-disk
    around it (an edge in three or more faces, or fans that meet only at the vertex), so no step may move, remove
    or re-connect it: any operation there could tear or glue the surface."""
    n = len(v)
    edges, side, count = _edges(f)
    boundary, locked = np.zeros(n, bool), np.zeros(n, bool)
    boundary[edges[count == 1].ravel()] = True
    locked[edges[count > 2].ravel()] = True
    flat = f.ravel()
    pair, s1, s2 = _two_face_edges(side, count)
    normal = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n1, n2 = normal[s1 // 3], normal[s2 // 3]
    crease = _dot(n1, n2) < COS_FEATURE * np.sqrt(_sq(n1) * _sq(n2))
    sharp = np.r_[edges[count == 1], edges[pair[crease]]]
    feature = np.zeros(n, bool)
    feature[sharp.ravel()] = True
    # fans: a corner (face, vertex) joins the corner of the same vertex in the face across each two-face edge
    links = [[_corner_at(s1, end, flat), _corner_at(s2, end, flat)] for end in edges[pair].T]
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    links = np.concatenate(links, 1)
    graph = coo_matrix((np.ones(links.shape[1]), (links[0], links[1])), shape=(len(flat), len(flat)))
    fan = connected_components(graph, directed=False)[1]
    fans = np.bincount(np.unique(flat * len(flat) + fan) // len(flat), minlength=n)
    locked |= fans > 1
    return boundary & ~locked, feature & ~locked, locked, sharp


def _corner_at(side: np.ndarray, vertex: np.ndarray, flat: np.ndarray) -> np.ndarray:
    """The corner (3 face + k) of ``vertex`` on face side ``side`` (3 face + k, from corner k to corner k+1)."""
    following = side - side % 3 + (side % 3 + 1) % 3
    return np.where(flat[side] == vertex, side, following)


def _sub(a, b):
    return [a[0] - b[0], a[1] - b[1], a[2] - b[2]]


def _pdot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _normal(a, b, c):
    """Twice the area times the unit normal of triangle a b c: (b - a) × (c - a), written out (it runs most)."""
    ux, uy, uz, wx, wy, wz = b[0] - a[0], b[1] - a[1], b[2] - a[2], c[0] - a[0], c[1] - a[1], c[2] - a[2]
    return [uy * wz - uz * wy, uz * wx - ux * wz, ux * wy - uy * wx]


class _Mesh:
    """The mesh for the sequential steps (collapse, flip): positions and faces as Python lists, the faces around
    each vertex in the order they arrived, dead flags, and the feature edges as (low, high) pairs. Plain lists
    make every visit follow index order; the set of pairs is only asked for membership, never iterated."""

    def __init__(self, v: np.ndarray, f: np.ndarray, tiny: float, sharp: np.ndarray):
        self.p, self.f = v.tolist(), f.tolist()
        self.alive, self.dead = [True] * len(f), [False] * len(v)
        by_vertex = (np.argsort(f.ravel(), kind="stable") // 3).tolist()
        start = np.r_[0, np.cumsum(np.bincount(f.ravel(), minlength=len(v)))].tolist()
        self.vf = [by_vertex[start[x]:start[x + 1]] for x in range(len(v))]
        self.tiny = tiny  # twice the smallest area a face may have
        self.edges = _edges(f)[0]  # as built
        self.sharp = set(map(tuple, np.sort(sharp, 1).tolist()))

    def shared(self, a: int, b: int) -> list[int]:
        """The faces on edge a b."""
        return [i for i in self.vf[a] if b in self.f[i]]

    def ring(self, a: int) -> list[int]:
        """The neighbours of ``a``, in the order its faces list them."""
        return list(dict.fromkeys(x for i in self.vf[a] for x in self.f[i] if x != a))

    def is_sharp(self, a: int, b: int) -> bool:
        return (a, b) in self.sharp if a < b else (b, a) in self.sharp

    def normal(self, i: int):
        return _normal(*(self.p[x] for x in self.f[i]))

    def agrees(self, n, ref) -> bool:
        """Whether a face with normal ``n`` is not degenerate and not folded over against ``ref``."""
        return _pdot(n, n) > self.tiny * self.tiny and _pdot(n, ref) > 0

    def faces(self) -> np.ndarray:
        return np.array([face for face, ok in zip(self.f, self.alive) if ok], np.int64).reshape(-1, 3)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Live vertices [V', 3], faces re-indexed [F', 3] and the old index of each live vertex [V']."""
        keep = np.flatnonzero(~np.array(self.dead))
        new = np.full(len(self.dead), -1)
        new[keep] = np.arange(len(keep))
        return np.array(self.p, np.float64)[keep], new[self.faces()], keep

    def collapse(self, r: int, k: int, p, shared: list[int], on_feature: bool) -> None:
        """Removes vertex r into k, which moves to ``p``; the faces on edge r k go, r's feature edges (if
        ``on_feature``) become k's."""
        for x in self.ring(r) if on_feature else ():
            if self.is_sharp(r, x):
                self.sharp.remove((min(r, x), max(r, x)))
                if x != k:
                    self.sharp.add((min(k, x), max(k, x)))
        for i in shared:
            self.alive[i] = False
            for x in self.f[i]:
                self.vf[x].remove(i)
        for i in self.vf[r]:
            self.f[i] = [k if x == r else x for x in self.f[i]]
            self.vf[k].append(i)
        self.vf[r], self.dead[r], self.p[k] = [], True, list(p)


def _collapse_short(mesh: _Mesh, lo: float, hi: float, feature: np.ndarray, locked: np.ndarray) -> None:
    """Collapses edges shorter than ``lo``, shortest first, in passes until none can go.

    An edge off the features goes to its midpoint; an edge from there to a feature vertex onto that vertex; a
    feature edge onto one of its ends, removing the other only where the feature line runs nearly straight
    (COS_FEATURE). Any other edge between two feature vertices stays: collapsing it would pinch the surface or
    fold a feature line onto another.
    A later pass retries an edge only if a collapse changed the faces around its ends after it last failed: else it
    would fail again for the same reason.
    """
    feature, locked = feature.tolist(), locked.tolist()
    p, f, vf = mesh.p, mesh.f, mesh.vf
    clock, changed, failed = 0, [0] * len(p), {}  # collapses so far, the last one at each vertex, each edge's failure
    edges = mesh.edges
    while len(edges):
        pos = np.array(p)
        length = _sq(pos[edges[:, 0]] - pos[edges[:, 1]])
        order = np.argsort(length, kind="stable")
        start = clock
        for a, b in edges[order[length[order] < lo * lo]].tolist():
            if mesh.dead[a] or mesh.dead[b] or locked[a] or locked[b] or failed.get((a, b), -1) >= max(changed[a],
                                                                                                        changed[b]):
                continue
            (ax, ay, az), (bx, by, bz) = p[a], p[b]
            if (ax - bx) ** 2 + (ay - by) ** 2 + (az - bz) ** 2 >= lo * lo:
                continue
            shared = mesh.shared(a, b)
            if not 1 <= len(shared) <= 2:
                continue
            if not feature[a] and not feature[b]:
                options = [(a, b, [(ax + bx) / 2, (ay + by) / 2, (az + bz) / 2])]
            elif feature[a] != feature[b]:
                options = [(a, b, p[b])] if feature[b] else [(b, a, p[a])]
            elif (a, b) in mesh.sharp:
                options = [(r, k, p[k]) for r, k in ((a, b), (b, a)) if not _corner(mesh, r, k)]
            else:
                options = []
            for r, k, q in options:
                if _can_collapse(mesh, r, k, q, shared, hi):
                    mesh.collapse(r, k, q, shared, feature[r])
                    clock += 1
                    for i in vf[k]:
                        for x in f[i]:
                            changed[x] = clock
                    break
            else:
                failed[a, b] = clock
        if clock == start:
            return
        fresh = np.array(changed) > start
        near = sorted({i for a in np.flatnonzero(fresh).tolist() for i in vf[a]})
        edges = _edges(np.array([f[i] for i in near], np.int64))[0]
        edges = edges[fresh[edges].any(1)]


def _corner(mesh: _Mesh, r: int, k: int) -> bool:
    """Whether feature vertex r must stay: it ends a feature line or joins several, or the line turns by more than
    30° there, coming from r's other feature neighbour and going on to k."""
    ends = [x for x in mesh.ring(r) if mesh.is_sharp(r, x)]
    if len(ends) != 2 or k not in ends:
        return True
    q = ends[0] if ends[1] == k else ends[1]
    d1, d2 = _sub(mesh.p[r], mesh.p[q]), _sub(mesh.p[k], mesh.p[r])
    scale = math.sqrt(_pdot(d1, d1) * _pdot(d2, d2))
    return scale > 0 and _pdot(d1, d2) < COS_FEATURE * scale


def _can_collapse(mesh: _Mesh, r: int, k: int, q, shared: list[int], hi: float) -> bool:
    """Whether removing r into k at ``q`` keeps edges up to ``hi``, keeps the surface a manifold and folds no face
    over. The length test, the one that fails most, goes first. Manifold: the link condition (the only common
    neighbours of r and k are the edge's opposite corners), no face twice (r c d and k c d both there: a
    tetrahedron), no component and no ear tip left without faces."""
    f, p, vf = mesh.f, mesh.p, mesh.vf
    qx, qy, qz = q
    ring_r, ring_k = {x for i in vf[r] for x in f[i]}, {x for i in vf[k] for x in f[i]}
    for x in ring_r | ring_k:  # r and k themselves lie within lo of q
        ux, uy, uz = p[x]
        ux, uy, uz = ux - qx, uy - qy, uz - qz
        if ux * ux + uy * uy + uz * uz > hi * hi:
            return False
    opposite = {x for i in shared for x in f[i]} - {r, k}
    if (ring_r & ring_k) - {r, k} != opposite:
        return False
    if all(i in shared for i in vf[r] + vf[k]) or any(all(i in shared for i in vf[x]) for x in opposite):
        return False
    if len(opposite) == 2:
        c, d = opposite
        if all(any(c in f[i] and d in f[i] for i in vf[x] if i not in shared) for x in (r, k)):
            return False
    moved = [i for i in vf[r] if i not in shared]
    if q != p[k]:
        moved += [i for i in vf[k] if i not in shared]
    ref, tiny = None, mesh.tiny * mesh.tiny
    for i in moved:
        x, y, z = f[i]
        old = _normal(p[x], p[y], p[z])
        new = _normal(q if x == r or x == k else p[x], q if y == r or y == k else p[y], q if z == r or z == k else p[z])
        if _pdot(old, old) <= tiny:  # a degenerate face has no normal of its own: use the ring's
            if ref is None:
                ref = [sum(c) for c in zip(*(mesh.normal(j) for j in vf[r] + vf[k]))]
            old = ref
        if _pdot(new, new) <= tiny or _pdot(new, old) <= 0:
            return False
    return True


def _oriented(face: list[int], a: int, b: int) -> tuple[bool, int]:
    """Whether ``face`` runs from a to b, and its third vertex."""
    i = face.index(a)
    forward = face[(i + 1) % 3] == b
    return forward, face[(i + 2) % 3] if forward else face[(i + 1) % 3]


def _flip_to_valence(mesh: _Mesh, boundary: np.ndarray, locked: np.ndarray) -> None:
    """One pass over the non-feature edges in index order: flips edge a b (faces a b c and b a d) to c d where that
    lowers the summed deviation of the four valences from 6 (4 on the boundary), unless edge c d exists already or
    a new face would be degenerate or fold over against the pair it replaces.

    The quads of all edges and their valence tests are worked out at once beforehand. The pass then visits, in
    index order, only the edges that pass, and those whose quad a flip has since touched (a heap keeps them in
    order); an edge looks up its faces again only if a flip changed them (the four outer edges of its quad)."""
    import heapq

    f = mesh.faces()
    edges, side, count = _edges(f)
    excess = np.bincount(edges.ravel(), minlength=len(mesh.p)) - np.where(boundary, 4, 6)
    pair, s1, s2 = _two_face_edges(side, count)
    flat = f.ravel()
    third1, third2 = (flat[s - s % 3 + (s % 3 + 2) % 3] for s in (s1, s2))
    forward1 = flat[s1] == edges[pair, 0]
    quads = np.c_[edges[pair], np.where(forward1, third1, third2), np.where(forward1, third2, third1)]  # a b c d
    gain = np.abs(excess[quads] + [-1, -1, 1, 1]).sum(1) < np.abs(excess[quads]).sum(1)
    by_vertex = np.argsort(quads.ravel(), kind="stable") // 4  # the quads each vertex is in, ascending
    start = np.r_[0, np.cumsum(np.bincount(quads.ravel(), minlength=len(mesh.p)))].tolist()
    by_vertex, quads = by_vertex.tolist(), quads.tolist()
    excess, locked, changed = excess.tolist(), locked.tolist(), set()
    todo, last = np.flatnonzero(gain).tolist(), -1  # ascending, so already a heap
    while todo:
        e = heapq.heappop(todo)
        if e == last:
            continue
        last = e
        a, b, c, d = quads[e]
        if locked[a] or locked[b] or (a, b) in mesh.sharp:
            continue
        ea, eb, ec, ed = excess[a], excess[b], excess[c], excess[d]
        if (a, b) not in changed and abs(ea - 1) + abs(eb - 1) + abs(ec + 1) + abs(ed + 1) >= (
                abs(ea) + abs(eb) + abs(ec) + abs(ed)):
            continue
        shared = mesh.shared(a, b)
        if len(shared) != 2:
            continue
        (fwd1, c), (fwd2, d) = (_oriented(mesh.f[i], a, b) for i in shared)
        if fwd1 == fwd2:  # the two faces disagree in orientation: there is no quad to flip in
            continue
        f1, f2 = shared if fwd1 else shared[::-1]
        if not fwd1:
            c, d = d, c
        ea, eb, ec, ed = excess[a], excess[b], excess[c], excess[d]
        if (abs(ea - 1) + abs(eb - 1) + abs(ec + 1) + abs(ed + 1) >= abs(ea) + abs(eb) + abs(ec) + abs(ed)
                or c == d or locked[c] or locked[d] or any(d in mesh.f[i] for i in mesh.vf[c])):
            continue
        ref = [s + t for s, t in zip(mesh.normal(f1), mesh.normal(f2))]
        new1, new2 = [c, a, d], [d, b, c]
        if not all(mesh.agrees(_normal(*(mesh.p[x] for x in face)), ref) for face in (new1, new2)):
            continue
        mesh.f[f1], mesh.f[f2] = new1, new2
        mesh.vf[b].remove(f1)
        mesh.vf[d].append(f1)
        mesh.vf[a].remove(f2)
        mesh.vf[c].append(f2)
        excess[a], excess[b], excess[c], excess[d] = ea - 1, eb - 1, ec + 1, ed + 1
        changed.update((min(x, y), max(x, y)) for x, y in ((a, c), (c, b), (b, d), (d, a)))
        for x in (a, b, c, d):
            for later in by_vertex[start[x]:start[x + 1]]:
                if later > e:
                    heapq.heappush(todo, later)


def _relax(v: np.ndarray, f: np.ndarray, fixed: np.ndarray) -> np.ndarray:
    """Moves each vertex not ``fixed`` to the uniform centroid of its neighbours, within its tangent plane (the
    plane of its area-weighted normal), which evens out the spacing without shrinking the surface."""
    edges = _edges(f)[0]
    n = len(v)
    degree = np.bincount(edges.ravel(), minlength=n)
    total = np.stack([np.bincount(edges[:, 0], v[edges[:, 1], j], n) + np.bincount(edges[:, 1], v[edges[:, 0], j], n)
                      for j in range(3)], 1)
    face_normal = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    normal = np.stack([np.bincount(f.ravel(), np.repeat(face_normal[:, j], 3), n) for j in range(3)], 1)
    length = np.sqrt(_sq(normal))
    normal = np.divide(normal, length[:, None], out=np.zeros_like(normal), where=length[:, None] > 0)
    step = total / np.maximum(degree, 1)[:, None] - v
    step -= _dot(step, normal)[:, None] * normal
    move = ~fixed & (degree > 0)
    v = v.copy()
    v[move] += step[move]
    return v


class _Surface:
    """The input to project onto: its triangles for interior vertices, its boundary segments for boundary ones."""

    def __init__(self, v: np.ndarray, f: np.ndarray):
        edges, _, count = _edges(f)
        self.faces = _Nearest(v[f])
        self.outline = _Nearest(v[edges[count == 1]]) if (count == 1).any() else None

    def project(self, v: np.ndarray, boundary: np.ndarray, locked: np.ndarray) -> np.ndarray:
        """Interior vertices onto the closest point of the surface, boundary vertices onto the closest point of
        its boundary; locked vertices stay."""
        v = v.copy()
        for pieces, rows in ((self.faces, ~boundary & ~locked), (self.outline, boundary)):
            rows = np.flatnonzero(rows)
            for part in np.array_split(rows, max(1, len(rows) // 8192)) if pieces and len(rows) else ():
                v[part] = pieces.closest(v[part])
        return v


class _Nearest:
    """Closest points on a set of triangles or segments, exact in float64, with scipy's k-d tree (no threads).

    A piece can hold a point within distance d of p only if its centroid lies within d plus its reach (its farthest
    corner from the centroid) of p. So the closest point on the pieces of the 16 nearest centroids is the closest
    of all wherever the 16th centroid lies farther than that plus the largest reach, which is almost everywhere;
    elsewhere every piece passing the test is checked. Pieces reaching far more than most are checked for every
    point, so that one large face does not widen every search. A tie goes to the lowest index.
    """

    def __init__(self, corners: np.ndarray):
        from scipy.spatial import cKDTree

        self.corners = corners  # [M, 3 or 2, 3]
        self.centre = corners.mean(1)
        self.reach = np.sqrt(_sq(corners - self.centre[:, None]).max(1))
        big = self.reach > 4 * np.median(self.reach)
        self.big, self.small = np.flatnonzero(big), np.flatnonzero(~big)
        self.tree, self.widest = cKDTree(self.centre[self.small]), self.reach[self.small].max()

    def closest(self, p: np.ndarray) -> np.ndarray:
        """The closest point to each ``p`` [N, 3]."""
        n, k = len(p), min(16, len(self.small))
        gap, near = (x.reshape(n, k) for x in self.tree.query(p, k=k))
        near = self.small[near]
        bound = np.sqrt(_sq(_closest_on(p, self.corners[near[:, 0]]) - p))
        q, d = self._best(p, np.repeat(np.arange(n), k), near.ravel(), bound)
        unsure = np.flatnonzero(gap[:, -1] <= d + self.widest) if k < len(self.small) else np.zeros(0, int)
        if len(unsure):
            balls = self.tree.query_ball_point(p[unsure], d[unsure] + self.widest)
            row = np.repeat(np.arange(len(unsure)), [len(b) for b in balls])
            q[unsure] = self._best(p[unsure], row, self.small[np.concatenate(balls).astype(np.int64)], d[unsure])[0]
        return q

    def _best(self, p: np.ndarray, row: np.ndarray, piece: np.ndarray,
              bound: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The closest point to each ``p`` [N, 3] on the pieces offered for it (``piece`` [M] for ``row`` [M]) and
        the large ones, and its distance. Those that cannot come within ``bound`` [N] are not looked at."""
        row = np.r_[row, np.repeat(np.arange(len(p)), len(self.big))]
        piece = np.r_[piece, np.tile(self.big, len(p))]
        keep = np.sqrt(_sq(self.centre[piece] - p[row])) - self.reach[piece] <= bound[row] + 1e-9 * self.widest
        row, piece = row[keep], piece[keep]
        q = _closest_on(p[row], self.corners[piece])
        gap = _sq(q - p[row])
        order = np.lexsort((piece, gap, row))
        first = order[np.r_[True, row[order][1:] != row[order][:-1]]]
        return q[first], np.sqrt(gap[first])


def _closest_on(p: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """The closest point to each ``p`` [N, 3] on its triangle or segment ``corners`` [N, 3 or 2, 3]."""
    if corners.shape[1] == 2:
        return _closest_on_segment(p, corners[:, 0], corners[:, 1])
    a, b, c = corners[:, 0], corners[:, 1], corners[:, 2]
    n = np.cross(b - a, c - a)
    height, nn = _dot(p - a, n), _sq(n)
    q = p - np.divide(height, nn, out=np.zeros_like(height), where=nn > 0)[:, None] * n  # onto the plane
    inside = nn > 0
    for s, t in ((a, b), (b, c), (c, a)):
        inside &= _dot(np.cross(t - s, q - s), n) > 0
    sides = np.stack([_closest_on_segment(p, s, t) for s, t in ((a, b), (b, c), (c, a))])
    side = np.take_along_axis(sides, np.argmin(_sq(sides - p), 0)[None, :, None], 0)[0]
    return np.where(inside[:, None], q, side)


def _closest_on_segment(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The closest point to each ``p`` [N, 3] on segment a b [N, 3]."""
    d = b - a
    along, dd = _dot(p - a, d), _sq(d)
    return a + np.clip(np.divide(along, dd, out=np.zeros_like(along), where=dd > 0), 0, 1)[:, None] * d
