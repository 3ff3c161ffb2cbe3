"""Local repairs of fTetWild's tetrahedra that leave the boundary as it is: flips that raise the
smallest dihedral angles (2-3, 3-2, edge removal), and a split of the tetrahedra whose edges
all lie on the boundary.

    points, tets, record = repair_tetrahedra(points, tets, flip_below_deg=15.0)

fTetWild optimises a conformal energy, not dihedral angles, so a few flat tetrahedra survive
against the wall. Two flips of the classical repertoire (Joe 1995; Klingner and Shewchuk,
"Aggressive tetrahedral mesh improvement", 2007) mend many of them without moving a vertex:

- 2-3: two tetrahedra sharing an interior face become three around the edge joining their
  opposite vertices (valid where that edge crosses the face);
- 3-2: the three tetrahedra around an interior edge become two sharing the face of the ring
  (valid where the edge crosses that face);
- edge removal, its generalisation: the n <= 7 tetrahedra around an interior edge become the
  2 (n - 2) that join a triangulation of the ring's polygon to the edge's two ends, the
  triangulation chosen for the largest smallest angle (Shewchuk, "Two discrete optimization
  algorithms for the topological improvement of tetrahedral meshes", 2002).

A flip replaces tetrahedra that tile a region by others that tile the same region, so no
boundary triangle, vertex or volume changes. A flip is done only where it raises the smallest
dihedral angle of the tetrahedra it touches. A tetrahedron whose six edges all lie on the
boundary ("locked") has every P2 velocity node on the boundary; where a vertex is surrounded by
such tetrahedra its P1 pressure couples to no free velocity, the Taylor-Hood system is singular
and the Krylov solve stalls (benchmarks/results_meshing.md). Flips never make a locked
tetrahedron, and remove one where the new tetrahedra are no flatter than the old ones were or
than the locked one's split would make them; each one left is split at the
interior point that gives its four children the largest smallest dihedral angle (the centroid
made children several times flatter than their parent). The order of the work is fixed (worst
first, ties by index), so the same mesh gives the same result.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from cfd.meshdir import boundary_faces_of_tets
from foundation.geometry import tet_dihedral_angles_deg, tet_signed_volumes

LOCKED_SCORE = -1.0
"""Score of a tetrahedron with every edge on the boundary, below any dihedral angle."""
MAX_RING = 7
"""Largest ring of tetrahedra around an interior edge that edge removal replaces."""
VOLUME_TOLERANCE = 1e-9
"""A flip is valid when the new tetrahedra's volumes add up to the old ones' within this fraction."""


def locked_tets(tets: np.ndarray, boundary_edges: set[tuple[int, int]], n_points: int) -> np.ndarray:
    """(M,) True for the tetrahedra (M, 4) whose six edges are all in `boundary_edges`."""
    keys = np.array(sorted(a * n_points + b for a, b in boundary_edges), dtype=np.int64)
    pairs = np.array([(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)])
    edges = np.sort(tets[:, pairs], axis=2)
    return np.isin(edges[..., 0] * n_points + edges[..., 1], keys).all(axis=1)


class _Mesh:
    """Tetrahedra with vertex -> tetrahedra incidence, for local flips."""

    def __init__(self, points: np.ndarray, tets: np.ndarray, boundary_faces: np.ndarray,
                 boundary_edges: set[tuple[int, int]]) -> None:
        """tets (M, 4): a region of the mesh; boundary_faces (K, 3): the whole mesh's boundary
        triangles near it, boundary_edges: all of its boundary edges (a region's own border is
        not the boundary)."""
        self.points = points
        self.tets: list[tuple[int, ...]] = [tuple(int(v) for v in t) for t in tets]
        self.alive = [True] * len(self.tets)
        self.around: dict[int, set[int]] = {}
        for k, t in enumerate(self.tets):
            for v in t:
                self.around.setdefault(v, set()).add(k)
        self.boundary_faces = {tuple(sorted(f)) for f in boundary_faces.tolist()}
        self.boundary_edges = boundary_edges
        self._split_quality: dict[tuple[int, ...], float] = {}

    def locked(self, tet: tuple[int, ...]) -> bool:
        return all(tuple(sorted((tet[i], tet[j]))) in self.boundary_edges
                   for i in range(4) for j in range(i + 1, 4))

    def scores(self, tets: list[tuple[int, ...]]) -> np.ndarray:
        q = tet_dihedral_angles_deg(self.points, np.asarray(tets, dtype=np.int64)).min(axis=1)
        return np.array([LOCKED_SCORE if self.locked(t) else s for t, s in zip(tets, q)])

    def volume(self, tets: list[tuple[int, ...]]) -> np.ndarray:
        return tet_signed_volumes(self.points, np.asarray(tets, dtype=np.int64))

    def replace(self, old: list[int], new: list[tuple[int, ...]]) -> None:
        for k in old:
            self.alive[k] = False
            for v in self.tets[k]:
                self.around[v].discard(k)
        for t in new:
            self.tets.append(t)
            self.alive.append(True)
            for v in t:
                self.around.setdefault(v, set()).add(len(self.tets) - 1)

    def candidates(self, k: int) -> list[tuple[list[int], list[tuple[int, ...]]]]:
        """Every valid 2-3 flip across an interior face of tet k and 3-2 flip of an edge of it."""
        t = self.tets[k]
        out = []
        for i in range(4):
            face = tuple(v for j, v in enumerate(t) if j != i)
            if tuple(sorted(face)) in self.boundary_faces:
                continue
            shared = (self.around[face[0]] & self.around[face[1]] & self.around[face[2]]) - {k}
            if len(shared) != 1:
                continue
            n = shared.pop()
            d, e = t[i], next(v for v in self.tets[n] if v not in face)
            new = [(face[0], face[1], d, e), (face[1], face[2], d, e), (face[2], face[0], d, e)]
            out.append(([k, n], new))
        for i in range(4):
            for j in range(i + 1, 4):
                a, b = t[i], t[j]
                if tuple(sorted((a, b))) in self.boundary_edges:
                    continue
                removal = self.edge_removal(a, b)
                if removal is not None:
                    out.append(removal)
        return out

    def edge_removal(self, a: int, b: int) -> tuple[list[int], list[tuple[int, ...]]] | None:
        """The n tetrahedra around the interior edge (a, b), n <= MAX_RING, and the 2 (n - 2)
        that replace them: a triangulation of the ring's polygon, each triangle joined to a and
        to b, chosen (Klincsek's dynamic programme) for the largest smallest score; n = 3 is the
        3-2 flip. None where the ring is not one closed cycle."""
        ring = sorted(self.around[a] & self.around[b])
        if not 3 <= len(ring) <= MAX_RING:
            return None
        links = [tuple(v for v in self.tets[r] if v not in (a, b)) for r in ring]
        cycle = _cycle(links)
        if cycle is None:
            return None
        n = len(cycle)
        triangles = [(i, k, j) for i in range(n) for k in range(i + 1, n) for j in range(k + 1, n)]
        tets = [(cycle[i], cycle[k], cycle[j], apex) for i, k, j in triangles for apex in (a, b)]
        volume = self.volume(tets).reshape(-1, 2)
        score = self.scores(tets).reshape(-1, 2).min(axis=1)
        # a and b must lie on opposite sides of every triangle used
        score[~(volume[:, 0] * volume[:, 1] < 0)] = -np.inf
        quality = {tri: q for tri, q in zip(triangles, score)}
        best, choice = {}, {}
        for gap in range(2, n):
            for i in range(n - gap):
                j = i + gap
                options = [(min(quality[(i, k, j)], best.get((i, k), np.inf), best.get((k, j), np.inf)), k)
                           for k in range(i + 1, j)]
                best[(i, j)], choice[(i, j)] = max(options)
        if not np.isfinite(best[(0, n - 1)]):
            return None
        new: list[tuple[int, ...]] = []
        stack = [(0, n - 1)]
        while stack:
            i, j = stack.pop()
            if j - i < 2:
                continue
            k = choice[(i, j)]
            new += [(cycle[i], cycle[k], cycle[j], a), (cycle[i], cycle[k], cycle[j], b)]
            stack += [(i, k), (k, j)]
        return ring, new

    def best_flip(self, k: int) -> tuple[list[int], list[tuple[int, ...]]] | None:
        best, best_score = None, None
        for old, new in self.candidates(k):
            old_volume = float(np.abs(self.volume([self.tets[o] for o in old])).sum())
            new_volume = np.abs(self.volume(new))
            if (new_volume <= VOLUME_TOLERANCE * old_volume).any() or \
                    abs(float(new_volume.sum()) - old_volume) > VOLUME_TOLERANCE * old_volume:
                continue                       # the new tetrahedra overlap or leave a gap: not a flip
            old_tets = [self.tets[o] for o in old]
            before = float(self.scores(old_tets).min())
            after = float(self.scores(new).min())
            if before == LOCKED_SCORE:
                # unlocking must not cost more than the split would, nor make the region worse
                bound = min(float(tet_dihedral_angles_deg(self.points, np.asarray(old_tets)).min()),
                            min(self.split_quality(t) for t in old_tets if self.locked(t)))
                accept = after >= bound
            else:
                accept = after > before + 1e-9
            if accept and (best_score is None or after > best_score):
                best, best_score = (old, new), after
        return best

    def split_quality(self, tet: tuple[int, ...]) -> float:
        """Smallest dihedral angle of the children of `tet` split at its best interior point."""
        if tet not in self._split_quality:
            t = np.asarray(tet, dtype=np.int64)
            weights = best_split_weights(self.points, t)
            self._split_quality[tet] = float(_children_quality(self.points, t, weights[None])[0])
        return self._split_quality[tet]

    def result(self) -> np.ndarray:
        tets = np.asarray([t for t, a in zip(self.tets, self.alive) if a], dtype=np.int64)
        negative = self.volume(list(map(tuple, tets))) < 0
        tets[negative] = tets[negative][:, [0, 2, 1, 3]]
        return tets


def _cycle(links: list[tuple[int, ...]]) -> list[int] | None:
    """The vertices of the edges `links` [(p, q), ...] in order around their one cycle, or None."""
    nxt: dict[int, list[int]] = {}
    for link in links:
        if len(link) != 2:
            return None
        p, q = link
        nxt.setdefault(p, []).append(q)
        nxt.setdefault(q, []).append(p)
    if len(nxt) != len(links) or any(len(v) != 2 for v in nxt.values()):
        return None
    start = min(nxt)
    cycle, prev = [start], None
    while len(cycle) < len(links):
        here = cycle[-1]
        step = next(v for v in nxt[here] if v != prev)
        if step == start:
            return None
        prev = here
        cycle.append(step)
    return cycle if cycle[0] in nxt[cycle[-1]] else None


def improve_by_flips(points: np.ndarray, tets: np.ndarray, target_deg: float = 15.0,
                     max_passes: int = 4) -> tuple[np.ndarray, dict[str, Any]]:
    """Flip tetrahedra (M, 4, positively oriented) on points (N, 3) whose smallest dihedral angle
    is below `target_deg` (and boundary-locked ones) while that raises the local minimum.
    Returns (tets (M', 4), positively oriented, the same boundary triangles, the input itself
    when nothing was flipped; record: flips, minimum dihedral before and after in degrees)."""
    tets = np.asarray(tets, dtype=np.int64)
    quality = tet_dihedral_angles_deg(points, tets).min(axis=1)
    before = float(quality.min())
    faces, _ = boundary_faces_of_tets(tets)
    edges = {tuple(sorted(e)) for f in faces.tolist() for e in ((f[0], f[1]), (f[1], f[2]), (f[2], f[0]))}
    bad = (quality < target_deg) | locked_tets(tets, edges, len(points))
    if not bad.any():
        return tets, {"flips_2_3": 0, "flips_3_2": 0, "edge_removals": 0, "min_dihedral_before_deg": before,
                      "min_dihedral_after_deg": before}
    # the flips touch the tetrahedra around the bad ones' vertices: work on two rings of them
    region = np.zeros(len(tets), dtype=bool)
    near = np.zeros(len(points), dtype=bool)
    near[tets[bad]] = True
    for _ in range(2):
        region |= near[tets].any(axis=1)
        near[tets[region]] = True
    mesh = _Mesh(np.asarray(points, dtype=np.float64), tets[region], faces[near[faces].all(axis=1)], edges)
    flips = {"2-3": 0, "3-2": 0, "edge": 0}
    for _ in range(max_passes):
        alive = np.flatnonzero(mesh.alive)
        current = np.asarray(mesh.tets, dtype=np.int64)[alive]
        scores = tet_dihedral_angles_deg(points, current).min(axis=1)
        scores[locked_tets(current, mesh.boundary_edges, len(points))] = LOCKED_SCORE
        worst = [int(alive[i]) for i in np.argsort(scores, kind="stable") if scores[i] < target_deg]
        done = 0
        for k in worst:
            if not mesh.alive[k]:
                continue
            flip = mesh.best_flip(k)
            if flip is not None:
                mesh.replace(*flip)
                flips[{2: "2-3", 3: "3-2"}.get(len(flip[0]), "edge")] += 1
                done += 1
        if not done:
            break
    out = np.vstack([tets[~region], mesh.result()]) if sum(flips.values()) else tets
    return out, {"flips_2_3": flips["2-3"], "flips_3_2": flips["3-2"], "edge_removals": flips["edge"],
                 "min_dihedral_before_deg": before,
                 "min_dihedral_after_deg": float(tet_dihedral_angles_deg(points, out).min())}


def _children(points: np.ndarray, tet: np.ndarray, inner: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points and (4 C, 4) children of `tet` (4,) split at each of the points `inner` (C, 3)."""
    everything = np.vstack([points[tet], inner])
    local = np.arange(4)
    kids = []
    for c in range(len(inner)):
        for i in range(4):
            child = local.copy()
            child[i] = 4 + c          # replacing one vertex of a positive tet by an inner point keeps the orientation
            kids.append(child)
    return everything, np.asarray(kids)


def _children_quality(points: np.ndarray, tet: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """(C,) smallest dihedral angle of the four children of `tet` split at barycentric `weights` (C, 4)."""
    everything, kids = _children(points, tet, weights @ points[tet])
    return tet_dihedral_angles_deg(everything, kids).min(axis=1).reshape(-1, 4).min(axis=1)


def best_split_weights(points: np.ndarray, tet: np.ndarray, rounds: int = 8) -> np.ndarray:
    """(4,) barycentric weights of the interior point whose four children have the largest
    smallest dihedral angle: the best of a lattice of interior points, then a pattern search that
    moves weight between pairs of vertices, halving its step each round."""
    grid = np.array([w for w in np.ndindex(5, 5, 5, 5) if min(w) >= 1], dtype=np.float64)
    grid /= grid.sum(axis=1, keepdims=True)
    grid = np.vstack([np.full(4, 0.25), grid])
    best = grid[int(np.argmax(_children_quality(points, tet, grid)))]
    moves = np.array([np.eye(4)[i] - np.eye(4)[j] for i in range(4) for j in range(4) if i != j])
    step = 0.05
    for _ in range(rounds):
        trial = best + step * moves
        trial = trial[trial.min(axis=1) > 0.02]
        if len(trial):
            q = _children_quality(points, tet, np.vstack([best, trial]))
            if q.argmax() > 0:
                best = trial[q.argmax() - 1]
                continue
        step *= 0.5
    return best


def split_boundary_locked_tets(points: np.ndarray, tets: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Split every tetrahedron (M, 4, positively oriented) whose six edges all lie on the boundary
    at the interior point of `best_split_weights`; its four children have interior edges and the
    boundary triangles are unchanged. Returns (points, tets (positively oriented), count)."""
    faces, _ = boundary_faces_of_tets(tets)
    edges = {tuple(sorted(e)) for f in faces.tolist() for e in ((f[0], f[1]), (f[1], f[2]), (f[2], f[0]))}
    locked = np.flatnonzero(locked_tets(tets, edges, len(points))) if edges else np.zeros(0, dtype=np.int64)
    if not len(locked):
        return points, tets, 0
    inner = np.array([best_split_weights(points, tets[k]) @ points[tets[k]] for k in locked])
    c = len(points) + np.arange(len(locked))
    t = tets[locked]
    children = np.concatenate([np.stack([c, t[:, 1], t[:, 2], t[:, 3]], 1),
                               np.stack([t[:, 0], c, t[:, 2], t[:, 3]], 1),
                               np.stack([t[:, 0], t[:, 1], c, t[:, 3]], 1),
                               np.stack([t[:, 0], t[:, 1], t[:, 2], c], 1)])
    keep = np.ones(len(tets), dtype=bool)
    keep[locked] = False
    return np.vstack([points, inner]), np.vstack([tets[keep], children]), int(len(locked))


def repair_tetrahedra(points: np.ndarray, tets: np.ndarray, flip_below_deg: float = 15.0
                      ) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """Flips, then a split of the locked tetrahedra flips could not remove, then flips again where
    a split was made. points (N, 3), tets (M, 4) positively oriented. Returns (points (N', 3),
    tets (M', 4) positively oriented, record: flips, splits, smallest dihedral angle before and
    after in degrees)."""
    before = float(tet_dihedral_angles_deg(points, tets).min())
    tets, first = improve_by_flips(points, tets, flip_below_deg)
    points, tets, split = split_boundary_locked_tets(points, tets)
    kinds = ("flips_2_3", "flips_3_2", "edge_removals")
    flips = {k: first[k] for k in kinds}
    if split:
        tets, second = improve_by_flips(points, tets, flip_below_deg)
        flips = {k: flips[k] + second[k] for k in kinds}
    return points, tets, {**flips, "split_locked": split,
                          "min_dihedral_before_deg": before,
                          "min_dihedral_after_deg": float(tet_dihedral_angles_deg(points, tets).min())}
