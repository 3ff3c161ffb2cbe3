"""Reference collecting-system layouts: the HuBMAP CCF Visible Human Female ureter models.

`load_hubmap_template(path)` reads one glTF scene (renal pelvis, major and minor calyces,
ureter) into a `Template` in the phantom's kidney-local frame (u medial, v anterior,
w superior; mm), which `kidmesh.phantom.anatomy.draw_anatomy` scales and jitters.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, replace

import numpy as np

HUBMAP_FILES = {"left": "VH_F_Ureter_L.glb", "right": "VH_F_Ureter_R.glb"}
HUBMAP_ATTRIBUTION = ("HuBMAP CCF 3D Reference Object Library (Browne, Schlehlein, Herr, Quardokus, "
                      "Bueckle, Borner 2022), Visible Human Female ureter models, CC BY 4.0")
# glTF scene axes of the HuBMAP models: x patient-left, y superior, z anterior (metres).
_GLTF_TO_RAS = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])


@dataclass(frozen=True)
class Template:
    """A reference collecting-system layout in kidney-local mm (u medial, v anterior, w superior;
    origin at the centre of the calyx tips' bounding box)."""

    source: str
    side: str
    pelvis_center: np.ndarray
    pelvis_axes: np.ndarray           # (3, 3) rows: principal axes
    pelvis_semi: np.ndarray           # (3,) semi-axes from the vertex covariance
    pelvis_ap_axis: int               # the principal axis closest to anterior-posterior
    branches: np.ndarray              # (n_major, 3) major calyx centroids
    tips: tuple[np.ndarray, ...]      # per major calyx: (n_minor, 3) minor calyx ends
    upj: np.ndarray                   # first point of the ureter centreline
    ureter: np.ndarray                # (K, 3) proximal ureter centreline from the UPJ down
    kidney_axes: np.ndarray           # (3, 3) rows: principal axes of the tips, ordered like u, v, w

    def scaled(self, factor: float, rng: np.random.Generator) -> "Template":
        """Every position times `factor` about the origin, calyx points jittered by 1 mm (sd)."""
        def jitter(p: np.ndarray) -> np.ndarray:
            return p * factor + rng.normal(0.0, 1.0, np.shape(p))
        return replace(self, pelvis_center=self.pelvis_center * factor, pelvis_semi=self.pelvis_semi * factor,
                       branches=jitter(self.branches), tips=tuple(jitter(t) for t in self.tips),
                       upj=self.upj * factor, ureter=self.ureter * factor)

    def kidney_semi_axes(self, parenchyma_mm: float) -> np.ndarray:
        """Semi-axes (along `kidney_axes`) of the origin-centred ellipsoid that holds every tip at least
        `parenchyma_mm` inside its surface (the cortex over the papillae)."""
        tips = np.vstack(self.tips) @ self.kidney_axes.T
        inner = np.abs(tips).max(axis=0) + 1.0
        excess = np.sqrt(((tips / inner) ** 2).sum(axis=1)).max()
        return inner * max(excess, 1.0) * 1.02 + parenchyma_mm


def load_hubmap_template(path: str | os.PathLike) -> Template:
    """Read a HuBMAP CCF ureter scene (glTF binary with named pieces `..._renal_pelvis_*`,
    `..._major_calyx_*`, `..._minor_calyx_*`, `..._ureter`) into a `Template`.

    Minor calyces join the nearest major calyx; a minor calyx's end is its vertex farthest from
    that major calyx; the ureter centreline is the centroid of 3 mm slabs along w over the 70 mm
    below the pelvis.  Raises ValueError naming what is missing."""
    import trimesh      # late: slow to import, and only the hubmap family reads glTF

    path = os.fspath(path)
    scene = trimesh.load(path, force="scene")
    parts: dict[str, np.ndarray] = {}
    for node in scene.graph.nodes_geometry:
        transform, name = scene.graph[node]
        v = trimesh.transform_points(scene.geometry[name].vertices, transform) * 1000.0
        parts[name.lower()] = v @ _GLTF_TO_RAS.T
    pelvis = [v for n, v in parts.items() if "renal_pelvis" in n]
    majors = [v for n, v in sorted(parts.items()) if "major_calyx" in n]
    minors = [v for n, v in sorted(parts.items()) if "minor_calyx" in n]
    ureter = [v for n, v in parts.items() if n.endswith("ureter")]
    if len(pelvis) != 1 or not majors or len(minors) < 2 or len(ureter) != 1:
        raise ValueError(f"{path}: expected one renal pelvis, major and minor calyces and one ureter; "
                         f"found {sorted(parts)}")
    centre_p = pelvis[0].mean(axis=0)
    side = "left" if centre_p[0] < 0 else "right"          # RAS: the patient's left is -x
    mirror = np.array([1.0 if side == "left" else -1.0, 1.0, 1.0])
    branch_body = np.array([m.mean(axis=0) for m in majors])
    owner = [int(np.argmin(np.linalg.norm(branch_body - m.mean(axis=0), axis=1))) for m in minors]
    tip_body = np.array([m[np.argmax(np.linalg.norm(m - branch_body[o], axis=1))] for m, o in zip(minors, owner)])
    origin = 0.5 * (tip_body.min(axis=0) + tip_body.max(axis=0))

    def local(p: np.ndarray) -> np.ndarray:
        return (np.asarray(p) - origin) * mirror

    pel = local(pelvis[0])
    c = pel.mean(axis=0)
    eigval, eigvec = np.linalg.eigh(np.cov((pel - c).T))
    axes = eigvec.T
    ur = local(ureter[0])
    top = ur[np.argmin(np.linalg.norm(ur - c, axis=1))]
    below = ur[(ur[:, 2] <= top[2]) & (ur[:, 2] > top[2] - 70.0)]
    slab = np.floor((top[2] - below[:, 2]) / 3.0).astype(int)
    centreline = np.array([below[slab == k].mean(axis=0) for k in np.unique(slab)])
    kept = [j for j in range(len(majors)) if j in owner]
    tips_local = np.array([local(t) for t in tip_body])
    _, vec = np.linalg.eigh(np.cov(tips_local.T))
    order = [int(np.argmax(np.abs(vec[d]))) for d in range(3)]   # PCA axis closest to u, v, w
    if len(set(order)) == 3:
        k_axes = vec[:, order].T
        k_axes *= np.sign(np.diag(k_axes))[:, None]
    else:                                                        # no clear assignment: local axes
        k_axes = np.eye(3)
    tips = tuple(np.array([local(t) for t, o in zip(tip_body, owner) if o == j]) for j in kept)
    return Template(source=os.path.basename(path), side=side, pelvis_center=c, pelvis_axes=axes,
                    pelvis_semi=np.sqrt(3.0 * np.maximum(eigval, 1e-6)),
                    pelvis_ap_axis=int(np.argmax(np.abs(axes[:, 1]))),
                    branches=np.array([local(branch_body[j]) for j in kept]), tips=tips,
                    upj=centreline[0], ureter=centreline, kidney_axes=k_axes)
