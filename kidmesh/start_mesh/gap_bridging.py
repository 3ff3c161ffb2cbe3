"""Join the pieces of a segmentation that a narrow lumen split, along the image's brightest path.

A pre-operative UPJ narrows to a lumen thinner than a voxel. The image still shows it, by partial
volume, as a chain of voxels brighter than the tissue around it (z-scores 1.7-3 on the 1 mm
phantoms against 0 for tissue and about 5 inside the pelvis), but a segmentation thresholded at
0.5 breaks there, and its largest component then loses the whole ureter below the stenosis
(on the synthetic test split: HD95 15-28 mm on five volumes, where even the true mask through
the same post-processing does no better). The stenosis is the flow's main resistance, so a
mesh without it is no use for CFD.

Each other component of at least `min_voxels`, tube-like (elongation at least `min_elongation`),
whose nearest voxel lies within `max_gap_voxels` of the main body is joined to it by the minimal
path of cost exp(-z) (z the crop's intensity z-score) between the two nearest voxels,
face-connected and two voxels wide so that marching cubes closes it as a tube that survives the
surface's smoothing, if that path is bright: the mean z-score of its voxels outside both pieces
is at least `min_path_z`. Components are taken largest first, each joined one becomes part of
the body, and the passes repeat until none joins (a piece beyond reach may be near one joined
after it).
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree
from skimage.graph import route_through_array

MIN_VOXELS = 4
# The widest gap a stenosis leaves between the body and a piece of the system (voxels). Why each
# constant here has its value: benchmarks/results_network.md, "Figures behind the constants".
MAX_GAP_VOXELS = 8.0
MIN_PATH_Z = 1.0
# A cut-off piece of ureter or infundibulum is a tube; a bright compact blob beside the system is
# another structure.
MIN_ELONGATION = 2.0
# A simple renal cyst is a ball; the collecting system is not, even a giant hydronephrotic pelvis.
# A largest piece rounder than this, beside a tube-like piece at least half its size, is a cyst.
BALL_ELONGATION = 1.2
PATH_MARGIN_VOXELS = 3
# Face-connected pieces of the main component smaller than this stay as they are: joining the
# small ones too adds bumps.
MIN_TOUCHING_VOXELS = 20


def elongation(piece: np.ndarray) -> float:
    """sqrt(largest / smallest eigenvalue) of the second moments of a voxel set (S, S, S) bool,
    each voxel counted as a unit cube (1 for a ball, about L / w for a tube L long, w wide)."""
    idx = np.argwhere(piece).astype(np.float64)
    centred = idx - idx.mean(axis=0)
    moments = centred.T @ centred / len(idx) + np.eye(3) / 12.0
    eig = np.linalg.eigvalsh(moments)
    return float(np.sqrt(eig[2] / eig[0]))


def _components(seg: np.ndarray) -> tuple[np.ndarray, int, np.ndarray]:
    """26-connected labels of seg (S, S, S) bool, their number, and the voxel count per label
    (index 0, the background, set to 0)."""
    labels, n = ndimage.label(seg, structure=np.ones((3, 3, 3), dtype=bool))
    sizes = np.bincount(labels.ravel())
    sizes[0] = 0
    return labels, n, sizes


def _main_label(labels: np.ndarray, sizes: np.ndarray, min_elongation: float) -> int:
    """Label of the collecting system among the components: the largest, unless it is a ball
    (elongation < BALL_ELONGATION) and a tube-like component (elongation >= min_elongation) of at
    least half its size exists; then the largest of those."""
    order = [int(k) for k in np.argsort(sizes)[::-1] if sizes[k] > 0]
    if len(order) < 2 or elongation(labels == order[0]) >= BALL_ELONGATION:
        return order[0]
    tubes = [k for k in order[1:] if 2 * sizes[k] >= sizes[order[0]] and elongation(labels == k) >= min_elongation]
    return tubes[0] if tubes else order[0]


def main_component(seg: np.ndarray, min_elongation: float = MIN_ELONGATION) -> np.ndarray:
    """The 26-connected component of seg (S, S, S) bool taken as the collecting system (all False
    if seg is empty): the largest, unless a simple cyst beside the system is larger (see
    BALL_ELONGATION)."""
    labels, n, sizes = _components(seg)
    return labels == _main_label(labels, sizes, min_elongation) if n else np.zeros_like(seg, dtype=bool)


def bridge_gaps(seg: np.ndarray, image: np.ndarray, max_gap_voxels: float = MAX_GAP_VOXELS,
                min_voxels: int = MIN_VOXELS, min_path_z: float = MIN_PATH_Z,
                min_elongation: float = MIN_ELONGATION) -> tuple[np.ndarray, int]:
    """seg (S, S, S) bool, image (S, S, S) z-scored intensities -> (the main 26-connected
    component (`main_component`: the largest, unless that is a cyst) with the pieces joined to it,
    bool (S, S, S); the number of pieces joined).

    The largest component itself may hang together by an edge or a corner only, where marching
    cubes (which joins voxels by faces) splits its surface, and the surface's largest piece then
    drops the rest (a ureter touching the pelvis diagonally). Its face-connected pieces of at
    least MIN_TOUCHING_VOXELS are therefore joined first, by the same two-voxel-wide tube, whatever
    their shape and brightness: the segmentation already holds them together."""
    labels, n, sizes = _components(seg)
    if n == 0:
        return np.zeros_like(seg, dtype=bool), 0
    main_label = _main_label(labels, sizes, min_elongation)
    main = labels == main_label
    cost = np.exp(-np.clip(np.asarray(image, dtype=np.float64), -4.0, 4.0))
    faces, _ = ndimage.label(main)
    face_sizes = np.bincount(faces.ravel())
    face_sizes[0] = 0
    core_label = int(face_sizes.argmax())
    core = faces == core_label
    touching = [faces == k for k in np.argsort(face_sizes)[::-1]
                if k != core_label and face_sizes[k] >= MIN_TOUCHING_VOXELS]
    joined = _join_all(core, touching, cost, image, max_gap_voxels=2.0, min_path_z=-np.inf)
    body = main | core
    if n == 1 or max_gap_voxels <= 0:
        return body, joined
    apart = [labels == k for k in np.argsort(sizes)[::-1] if k != main_label and sizes[k] >= min_voxels]
    apart = [piece for piece in apart if elongation(piece) >= min_elongation]
    return body, joined + _join_all(body, apart, cost, image, max_gap_voxels, min_path_z)


def _join_all(body: np.ndarray, pieces: list[np.ndarray], cost: np.ndarray, image: np.ndarray,
              max_gap_voxels: float, min_path_z: float) -> int:
    """Join each of `pieces` (bool (S, S, S)) that `_join` accepts to `body` in place, in passes
    until none joins (a piece too far from the body may be near one joined later) -> how many."""
    joined = 0
    while pieces:
        tree = cKDTree(np.argwhere(body))
        left = [piece for piece in pieces if not _join(body, piece, tree, cost, image, max_gap_voxels, min_path_z)]
        if len(left) == len(pieces):
            break
        joined += len(pieces) - len(left)
        pieces = left
    return joined


def _join(body: np.ndarray, piece: np.ndarray, tree: cKDTree, cost: np.ndarray, image: np.ndarray,
          max_gap_voxels: float, min_path_z: float) -> bool:
    """Join `piece` to `body` in place if it is close and the path between them bright."""
    piece_idx = np.argwhere(piece)
    dist, nearest = tree.query(piece_idx)
    j = int(dist.argmin())
    if dist[j] > max_gap_voxels:
        return False
    p, q = tree.data[nearest[j]].astype(int), piece_idx[j]
    lo = np.maximum(np.minimum(p, q) - PATH_MARGIN_VOXELS, 0)
    hi = np.minimum(np.maximum(p, q) + PATH_MARGIN_VOXELS + 1, body.shape)
    window = tuple(slice(a, b) for a, b in zip(lo, hi))
    path, _ = route_through_array(cost[window], tuple(p - lo), tuple(q - lo), fully_connected=False, geometric=True)
    path = np.asarray(path) + lo
    between = [tuple(x) for x in path if not (body[tuple(x)] or piece[tuple(x)])]
    if between and float(np.mean([image[x] for x in between])) < min_path_z:
        return False
    # Two voxels wide: a one-voxel tube vanishes under the surface's smoothing (a Gaussian of 0.7
    # voxel leaves it a peak of 0.27, under the 0.35 iso-level); the ureter pieces are two wide.
    tube = np.zeros_like(body)
    tube[tuple(path.T)] = True
    body |= ndimage.binary_dilation(tube, structure=np.ones((2, 2, 2), dtype=bool)) | piece
    return True
