"""KidMesh training losses (paper section III-E), all in normalised crop units.

Reconstruction terms, taken on every deformation stage's mesh P against the pseudo-gold mesh Q
(marching cubes of the cropped mask, unsmoothed):
    chamfer    sum_p min_q |p - q|^2 + sum_q min_p |q - p|^2 (reduction "sum": the paper's formula;
               "mean": each direction divided by its point count, PyTorch3D's convention)
    laplacian  mean_p |p - mean of the one-ring of p|^2
    normal     see LossConfig.normal_mode; n_q is the vertex normal of the pseudo-gold vertex nearest p
    edge       mean over edges |p - c|^2
    area       mean over faces 1/2 |(p1 - p) x (p2 - p)|^2 (the paper's formula)
    seal       mean_e (1 - delta_e) + lambda mean over adjacent face pairs (1 - n_i . n_j), with
               delta_e = s(A_i) s(A_j) the product of a smooth non-degeneracy indicator
               s(A) = A^2 / (A^2 + A0^2) of the two faces incident to edge e (A0 = fraction of the
               mean face area, held constant): a real gradient away from collapsing faces and folds.
The regularisers are means rather than the paper's sums, so that the weights alpha mean the same
at every mesh resolution (the authors' implementation used PyTorch3D's mean-reduced losses).
Extraction: sum_i gamma_i [rho_1 Dice + rho_2 BCE] over the three deep-supervision outputs,
upsampled (trilinear) to the mask size.

Refinement terms (the stage trainer's, `refinement_loss`; ours), in crop voxels, on a stage mesh P
that was given the mesh P_in, against samples T of a target surface (the exact one) with normals:
    surface_distance        mean_s H(dist(s, T)) + mean_t H(dist(t, S)), S area-weighted samples of
                            P (differentiable: barycentric points of its faces), dist point-to-plane
                            (along the nearest sample's normal) or point-to-point, H the Huber
                            function (unsquared beyond its threshold, so a few far points do not lead)
    sample_normal           mean_s (1 - n_s . n_t(s)), t(s) the target sample nearest s
    displacement_laplacian  mean_p |d_p - mean of the one-ring of d_p|^2, d = P - P_in
    edge_stretch            mean over edges (|e| / |e_in| - 1)^2
Their minimum is the target with the given mesh's tangential layout, never a shrunken mesh.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from scipy import ndimage
from scipy.spatial import cKDTree
from skimage import measure

from kidmesh.model.config import REFINEMENT_TERMS, LossConfig
from kidmesh.model.graph import MeshTopology, neighbour_mean


@dataclass
class GoldMesh:
    """Pseudo-gold mesh of one sample: points (Q, 3) and unit outward vertex normals (Q, 3)."""

    points: torch.Tensor
    normals: torch.Tensor

    def to(self, device) -> "GoldMesh":
        return GoldMesh(self.points.to(device), self.normals.to(device))


MIN_COMPONENT_VOXELS = 50


def clean_mask(mask: np.ndarray, min_voxels: int = MIN_COMPONENT_VOXELS) -> np.ndarray:
    """The paper's pseudo-gold post-processing: fill holes, drop components smaller than
    `min_voxels` (the largest component is always kept). (S, S, S) -> bool."""
    filled = ndimage.binary_fill_holes(np.asarray(mask) > 0)
    labels, n = ndimage.label(filled)
    if n <= 1:
        return filled
    sizes = np.bincount(labels.ravel())[1:]
    keep = (sizes >= min_voxels) | (sizes == sizes.max())
    return keep[labels - 1] & (labels > 0)


def pseudo_gold(mask: np.ndarray, clean: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Marching cubes (level 0.5, no smoothing) of a cropped mask (S, S, S) -> vertices (Q, 3) in
    normalised coordinates n = 2 i / (S - 1) - 1, faces (F, 3) outward, unit vertex normals (Q, 3).
    `clean`: first fill holes and drop components under 50 voxels (as the paper does)."""
    m = (np.asarray(mask) > 0)
    if m.sum() == 0:
        raise ValueError("empty mask: no pseudo-gold mesh")
    m = (clean_mask(m) if clean else m).astype(np.float32)
    size = np.asarray(m.shape, dtype=np.float64)
    verts, faces, _, _ = measure.marching_cubes(np.pad(m, 1), level=0.5)
    verts = (verts - 1.0) * 2.0 / (size - 1.0) - 1.0
    faces = faces.astype(np.int64)
    tri = verts[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    if np.einsum("ij,ij->", fn, tri[:, 0]) < 0:      # 6 x signed volume < 0: winding is inward
        faces = faces[:, [0, 2, 1]]
        fn = -fn
    normals = np.zeros_like(verts)
    for k in range(3):
        np.add.at(normals, faces[:, k], fn)
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    return verts.astype(np.float32), faces, normals.astype(np.float32)


@torch.no_grad()
def nearest_index(a: torch.Tensor, b: torch.Tensor, chunk: int = 4096) -> torch.Tensor:
    """Index into b (M, 3) of the nearest point of each row of a (N, 3); memory O(chunk M)."""
    return torch.cat([torch.cdist(a[s:s + chunk], b).argmin(dim=1) for s in range(0, a.shape[0], chunk)])


def chamfer(p: torch.Tensor, q: torch.Tensor, reduction: str = "mean") -> tuple[torch.Tensor, torch.Tensor]:
    """Bidirectional squared Chamfer distance of p (N, 3) and q (M, 3); also returns the
    nearest-q index of each p. The argmin is taken without gradient; the distances to the chosen
    neighbours carry it (the exact gradient of the piecewise-smooth minimum)."""
    i_pq = nearest_index(p.detach(), q.detach())
    i_qp = nearest_index(q.detach(), p.detach())
    d_pq = ((p - q[i_pq]) ** 2).sum(dim=1)
    d_qp = ((q - p[i_qp]) ** 2).sum(dim=1)
    if reduction == "sum":
        return d_pq.sum() + d_qp.sum(), i_pq
    return d_pq.mean() + d_qp.mean(), i_pq


def face_cross(v: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """(p1 - p0) x (p2 - p0) per face, (F, 3): twice the area times the unit normal."""
    p0, p1, p2 = v[faces[:, 0]], v[faces[:, 1]], v[faces[:, 2]]
    return torch.cross(p1 - p0, p2 - p0, dim=1)


def laplacian_loss(v: torch.Tensor, topo: MeshTopology) -> torch.Tensor:
    return ((v - neighbour_mean(v, topo)) ** 2).sum(dim=1).mean()


def edge_loss(v: torch.Tensor, topo: MeshTopology) -> torch.Tensor:
    return ((v[topo.edges[:, 0]] - v[topo.edges[:, 1]]) ** 2).sum(dim=1).mean()


def area_loss(v: torch.Tensor, topo: MeshTopology) -> torch.Tensor:
    return 0.5 * (face_cross(v, topo.faces) ** 2).sum(dim=1).mean()


def normal_loss(v: torch.Tensor, topo: MeshTopology, gold_normals_at_v: torch.Tensor, mode: str = "cosine",
                eps: float = 1e-12) -> torch.Tensor:
    """gold_normals_at_v: (V, 3) the pseudo-gold normal n_q of the gold vertex nearest each p."""
    faces = topo.faces
    if mode == "edge":
        p, k = v[topo.src], v[topo.dst]
        d = (p - k) / (p - k).norm(dim=1, keepdim=True).clamp(min=eps)
        return ((d * gold_normals_at_v[topo.src]).sum(dim=1) ** 2).mean()
    corners = faces.reshape(-1)
    # Each corner p of a face with its two face-mates p1, p2 in winding order: the face normal.
    rolled = torch.stack([faces, faces.roll(-1, dims=1), faces.roll(-2, dims=1)], dim=2).reshape(-1, 3)
    cross = torch.cross(v[rolled[:, 1]] - v[rolled[:, 0]], v[rolled[:, 2]] - v[rolled[:, 0]], dim=1)
    nq = gold_normals_at_v[corners]
    if mode == "literal":
        return ((cross * nq).sum(dim=1) ** 2).mean()
    unit = cross / cross.norm(dim=1, keepdim=True).clamp(min=eps)
    return (1.0 - (unit * nq).sum(dim=1)).mean()


def seal_loss(v: torch.Tensor, topo: MeshTopology, lam: float = 1.0, area_fraction: float = 0.1,
              reference_area: float | None = None, eps: float = 1e-12) -> torch.Tensor:
    """Seal surrogate; the collapse reference A0 is `reference_area` if given, else
    `area_fraction` x the current mean face area, held constant (no gradient through it)."""
    cross = face_cross(v, topo.faces)
    area = 0.5 * cross.norm(dim=1)
    a0 = (area_fraction * area.mean()).detach().clamp(min=eps) if reference_area is None else reference_area
    support = area ** 2 / (area ** 2 + a0 ** 2)
    f1, f2 = topo.edge_faces[:, 0], topo.edge_faces[:, 1]
    collapse = (1.0 - support[f1] * support[f2]).mean()
    unit = cross / cross.norm(dim=1, keepdim=True).clamp(min=eps)
    fold = (1.0 - (unit[f1] * unit[f2]).sum(dim=1)).mean()
    return collapse + lam * fold


def dice_loss(logits: torch.Tensor, target: torch.Tensor, eps: float = 1.0) -> torch.Tensor:
    """Soft Dice 1 - 2|P.M| / (|P| + |M|) per sample, averaged; logits, target (B, 1, ...)."""
    p = torch.sigmoid(logits).flatten(1)
    t = target.flatten(1)
    return (1.0 - (2.0 * (p * t).sum(1) + eps) / (p.sum(1) + t.sum(1) + eps)).mean()


def extraction_loss(seg_logits: list[torch.Tensor], mask: torch.Tensor, cfg: LossConfig) -> torch.Tensor:
    """Deep-supervised Dice + BCE; seg_logits coarse to fine, mask (B, 1, S, S, S) float {0, 1}."""
    total = mask.new_zeros(())
    for gamma, logits in zip(cfg.gamma, seg_logits):
        if logits.shape[-3:] != mask.shape[-3:]:
            logits = F.interpolate(logits, size=mask.shape[-3:], mode="trilinear", align_corners=False)
        total = total + gamma * (cfg.rho[0] * dice_loss(logits, mask)
                                 + cfg.rho[1] * F.binary_cross_entropy_with_logits(logits, mask))
    return total


def reconstruction_terms(v: torch.Tensor, topo: MeshTopology, gold: GoldMesh, cfg: LossConfig) -> dict[str, torch.Tensor]:
    """Every reconstruction term of one stage mesh (unweighted)."""
    ch, i_pq = chamfer(v, gold.points, cfg.chamfer_reduction)
    return {"chamfer": ch, "laplacian": laplacian_loss(v, topo),
            "normal": normal_loss(v, topo, gold.normals[i_pq], cfg.normal_mode),
            "edge": edge_loss(v, topo), "area": area_loss(v, topo),
            "seal": seal_loss(v, topo, cfg.seal_lambda, cfg.seal_area_fraction)}


RECONSTRUCTION_TERMS = ("chamfer", "laplacian", "normal", "edge", "area", "seal")


def kidmesh_loss(output, mask: torch.Tensor, golds: list[GoldMesh], cfg: LossConfig
                 ) -> tuple[torch.Tensor, dict[str, float]]:
    """Total loss L_Ext + L_Rec for a KidMeshOutput; returns the total and per-term values
    (summed over stages, averaged over the batch) for logging."""
    log = {name: 0.0 for name in RECONSTRUCTION_TERMS}
    rec = mask.new_zeros(())
    for stages, gold in zip(output.stages, golds):
        for stage in stages:
            terms = reconstruction_terms(stage.vertices, stage.topo, gold, cfg)
            for name, value in terms.items():
                weight = getattr(cfg, name)
                if weight:
                    rec = rec + weight * value
                log[name] += float(value.detach()) / len(golds)
    rec = rec / len(golds)
    ext = extraction_loss(output.seg_logits, mask, cfg)
    total = rec + cfg.extraction * ext
    log["extraction"] = float(ext.detach())
    log["total"] = float(total.detach())
    return total, log


# ------------------------------------------------------------------------------ refinement terms

#: Radii below half a crop voxel weigh as half a voxel: the crop resolves nothing thinner.
RADIUS_FLOOR_VOXELS = 0.5


@dataclass
class TargetSamples:
    """Area-weighted samples of a target surface: points (N, 3) and unit outward normals (N, 3),
    normalised crop units; radius_voxels (N,) the surface's local radius at each (crop voxels,
    `kidmesh.deformation_data.inscribed_radius`) or None; `tree` (a KD-tree on the points) is
    built when first needed."""

    points: torch.Tensor
    normals: torch.Tensor
    radius_voxels: torch.Tensor | None = None
    _tree: cKDTree | None = None

    def weights(self, power: float) -> torch.Tensor | None:
        """Per-sample weights (N,) of mean 1, proportional to radius^-power (power 1: every unit
        length of a tube weighs the same whatever its radius, where area weighting gives a
        thin ureteropelvic junction almost nothing); None for power 0."""
        if power == 0:
            return None
        if self.radius_voxels is None:
            raise ValueError("radius weighting needs the target's radii (a stage cache built before them: "
                             "rebuild it)")
        w = self.radius_voxels.double().clamp(min=RADIUS_FLOOR_VOXELS) ** -power
        return w / w.mean()

    @property
    def tree(self) -> cKDTree:
        if self._tree is None:
            self._tree = cKDTree(self.points.detach().cpu().numpy().astype(np.float64))
        return self._tree


def sample_mesh(vertices: torch.Tensor, faces: torch.Tensor, n: int, generator: torch.Generator | None = None
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """n area-weighted random points on a triangle mesh and their unit face normals, (n, 3) each,
    differentiable in `vertices` (V, 3): faces and barycentric weights are drawn without gradient."""
    tri = vertices[faces]
    cross = torch.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0], dim=1)
    area = 0.5 * cross.detach().norm(dim=1)
    face = torch.multinomial(area.clamp(min=0.0) + 1e-20, n, replacement=True, generator=generator)
    r1 = torch.rand(n, generator=generator, dtype=vertices.dtype).to(vertices.device)
    r2 = torch.rand(n, generator=generator, dtype=vertices.dtype).to(vertices.device)
    root = r1.sqrt()
    # Uniform on a triangle: (1 - sqrt r1) a + sqrt r1 (1 - r2) b + sqrt r1 r2 c
    weights = torch.stack([1.0 - root, root * (1.0 - r2), root * r2], dim=1)
    points = (weights.unsqueeze(2) * tri[face]).sum(dim=1)
    c = cross[face]
    return points, c / c.norm(dim=1, keepdim=True).clamp(min=1e-12)


def huber(d: torch.Tensor, delta: float) -> torch.Tensor:
    """Huber function of non-negative distances: d^2 / (2 delta) below delta, d - delta / 2 above
    (delta 0: d itself)."""
    if delta <= 0:
        return d
    return torch.where(d < delta, 0.5 * d * d / delta, d - 0.5 * delta)


def _distances(a: torch.Tensor, b: torch.Tensor, b_normals: torch.Tensor, mode: str) -> torch.Tensor:
    diff = a - b
    if mode == "point_to_plane":
        return (diff * b_normals).sum(dim=1).abs()
    return (diff.pow(2).sum(dim=1) + 1e-12).sqrt()


def _weighted_mean(values: torch.Tensor, weights: torch.Tensor | None) -> torch.Tensor:
    if weights is None:
        return values.mean()
    w = weights.to(values.dtype)
    return (values * w).sum() / w.sum()


def surface_terms(points: torch.Tensor, normals: torch.Tensor, target: TargetSamples, mode: str = "point_to_plane",
                  delta: float = 0.25, scale: float = 1.0, radius_power: float = 0.0
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    """(surface distance, sample normal) terms of mesh samples (points, normals (n, 3)) against
    target samples; distances times `scale` (normalised -> voxels) before the Huber function.
    radius_power > 0 weighs each target sample by TargetSamples.weights, and each mesh sample by
    its nearest target sample's weight."""
    to_target = torch.as_tensor(target.tree.query(points.detach().cpu().numpy().astype(np.float64))[1],
                                device=points.device)
    mesh_tree = cKDTree(points.detach().cpu().numpy().astype(np.float64))
    to_mesh = torch.as_tensor(mesh_tree.query(target.points.detach().cpu().numpy().astype(np.float64))[1],
                              device=points.device)
    tp, tn = target.points.to(points.dtype), target.normals.to(points.dtype)
    d_mesh = _distances(points, tp[to_target], tn[to_target], mode) * scale
    d_target = _distances(tp, points[to_mesh], normals[to_mesh], mode) * scale
    w_target = target.weights(radius_power)
    w_mesh = None if w_target is None else w_target.to(points.device)[to_target]
    w_target = None if w_target is None else w_target.to(points.device)
    distance = _weighted_mean(huber(d_mesh, delta), w_mesh) + _weighted_mean(huber(d_target, delta), w_target)
    return distance, _weighted_mean(1.0 - (normals * tn[to_target]).sum(dim=1), w_mesh)


def displacement_laplacian_loss(v: torch.Tensor, reference: torch.Tensor, topo: MeshTopology,
                                scale: float = 1.0) -> torch.Tensor:
    """mean |L d|^2 of the displacement d = (v - reference) * scale, L the uniform Laplacian."""
    d = (v - reference) * scale
    return ((d - neighbour_mean(d, topo)) ** 2).sum(dim=1).mean()


def edge_stretch_loss(v: torch.Tensor, reference: torch.Tensor, topo: MeshTopology, eps: float = 1e-12) -> torch.Tensor:
    """mean over edges (|e| / |e_reference| - 1)^2: scale-free, zero for any rigid motion."""
    a, b = topo.edges[:, 0], topo.edges[:, 1]
    length = (v[a] - v[b]).norm(dim=1)
    given = (reference[a] - reference[b]).norm(dim=1).clamp(min=eps)
    return ((length / given - 1.0) ** 2).mean()


def refinement_terms(v: torch.Tensor, topo: MeshTopology, reference: torch.Tensor, target: TargetSamples,
                     cfg: LossConfig, voxels_per_unit: float, generator: torch.Generator | None = None
                     ) -> dict[str, torch.Tensor]:
    """Every refinement term (unweighted) of a stage mesh v (V, 3) that was given `reference`
    (V, 3, the stage's input), against the target samples; voxels_per_unit = (S - 1) / 2."""
    terms: dict[str, torch.Tensor] = {}
    if cfg.surface_distance > 0 or cfg.sample_normal > 0:
        points, normals = sample_mesh(v, topo.faces, cfg.mesh_samples, generator)
        terms["surface_distance"], terms["sample_normal"] = surface_terms(
            points, normals, target, cfg.surface_distance_mode, cfg.huber_voxels, voxels_per_unit,
            cfg.radius_weight_power)
    if cfg.displacement_laplacian > 0:
        terms["displacement_laplacian"] = displacement_laplacian_loss(v, reference, topo, voxels_per_unit)
    if cfg.edge_stretch > 0:
        terms["edge_stretch"] = edge_stretch_loss(v, reference, topo)
    return terms


def refinement_loss(v: torch.Tensor, topo: MeshTopology, reference: torch.Tensor, target: TargetSamples,
                    cfg: LossConfig, voxels_per_unit: float, generator: torch.Generator | None = None
                    ) -> tuple[torch.Tensor, dict[str, float]]:
    """The weighted sum of the refinement terms and each term's value (for logging)."""
    terms = refinement_terms(v, topo, reference, target, cfg, voxels_per_unit, generator)
    total = v.new_zeros(())
    for name in REFINEMENT_TERMS:
        if name in terms and getattr(cfg, name) > 0:
            total = total + getattr(cfg, name) * terms[name]
    log = {name: float(terms[name].detach()) if name in terms else 0.0 for name in REFINEMENT_TERMS}
    log["total"] = float(total.detach())
    return total, log
