"""The whole KidMesh network: FEM -> (FSM -> DE stage, with vertex upsampling) x n -> mesh.

Order of one forward pass for one image (coarse to fine):
    mesh = template
    for each stage s:
        if s is one of the last `vu_steps` stages:
            vertex filter of the previous unpool (its new vertices have moved by now), then unpool
        features = FSM(FEM levels of stage s, mesh); mesh.vertices += DE_s(features, mesh)
        the stage's mesh is recorded (the reconstruction loss is taken on it)
    final vertex filter of the last unpool -> output mesh
The losses see each stage's full deformed mesh, so every new vertex gets a gradient before the
filter decides about it (a filter ahead of the loss would drop every new vertex of an untrained
network, whose zero-initialised heads move nothing, and they would never learn to move).
The template is stored in the state dict (buffers), so a checkpoint carries its own template.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from kidmesh.model.config import ModelConfig
from kidmesh.model.deformation import DeformationStage
from kidmesh.model.graph import MeshTopology, mesh_topology
from kidmesh.model.unet import UNet
from kidmesh.model.unpool import filter_vertices, fraction_keep, two_sided_keep, uniform_unpool
from kidmesh.model.vertex_sampling import VertexSampling
from kidmesh.start_mesh.segmentation_surface import segmentation_surface
from kidmesh.start_mesh.template_placement import closed_mesh_moments, place_template, segmentation_moments
from kidmesh.templates import load_template


@dataclass
class StageMesh:
    """A mesh produced by one stage: vertices (V, 3) normalised, its topology."""

    vertices: torch.Tensor
    topo: MeshTopology

    @property
    def faces(self) -> torch.Tensor:
        return self.topo.faces


@dataclass
class KidMeshOutput:
    """seg_logits: three (B, 1, s, s, s) deep-supervision logits (S/4, S/2, S);
    stages: per sample, the list of stage meshes; final: per sample, the filtered output mesh."""

    seg_logits: list[torch.Tensor]
    stages: list[list[StageMesh]]
    final: list[StageMesh]


class KidMeshNet(nn.Module):
    def __init__(self, config: ModelConfig, template_vertices: torch.Tensor, template_faces: torch.Tensor) -> None:
        super().__init__()
        config.validate()
        self.config = config
        self.fem = UNet(tuple(config.channels))
        s = config.input_size
        level_sizes = [s // 16, s // 8, s // 4, s // 2, s]
        self.fsms = nn.ModuleList()
        self.stages = nn.ModuleList()
        for k, levels in enumerate(config.stage_levels):
            width = config.stage_width(k)
            self.fsms.append(VertexSampling(width, [level_sizes[i] for i in levels], config.neighbourhood, config.offset_init,
                                 config.grid_spacing_voxels, config.fsm_gcn_layers, config.attention,
                                 config.attention_heads))
            self.stages.append(DeformationStage(width, config.de_layers))
        self.register_buffer("template_vertices", torch.as_tensor(template_vertices, dtype=torch.float32).clone())
        self.register_buffer("template_faces", torch.as_tensor(template_faces, dtype=torch.long).clone())
        mesh_topology(self.template_faces, self.template_vertices.shape[0])  # fail early on a bad template

    @property
    def n_stages(self) -> int:
        return len(self.config.stage_levels)

    def _filter(self, vertices: torch.Tensor, displacement: torch.Tensor, record) -> StageMesh:
        c = self.config
        if c.vertex_filter == "two_sided":
            keep = two_sided_keep(vertices, record, c.filter_low, c.filter_high)
        elif c.vertex_filter == "fraction":
            keep = fraction_keep(vertices, displacement, record, c.filter_fraction)
        else:
            keep = torch.ones(vertices.shape[0] - record.n_coarse, dtype=torch.bool, device=vertices.device)
        kept, faces, _ = filter_vertices(vertices, record, keep)
        return StageMesh(kept, mesh_topology(faces, kept.shape[0]))

    def start_vertices(self, seg_logits: torch.Tensor | None) -> torch.Tensor:
        """The template (V, 3) where the deformation starts: as stored, or placed on the finest
        segmentation (S, S, S) logits of this sample (`template_placement: segmentation`)."""
        if self.config.template_placement == "fixed" or seg_logits is None:
            return self.template_vertices
        with torch.no_grad():
            target = segmentation_moments(torch.sigmoid(seg_logits.detach()))
        # Moments from the buffers each time: a loaded state dict may carry another template.
        moments = closed_mesh_moments(self.template_vertices, self.template_faces)
        return place_template(self.template_vertices, moments, target)

    def start_mesh(self, seg_logits: torch.Tensor | None, image: torch.Tensor | None = None
                   ) -> tuple[torch.Tensor, torch.Tensor]:
        """(vertices (V, 3), faces (F, 3)) where the deformation starts: the segmentation's own
        surface (`segmentation_surface`; image: the sample's crop (S, S, S), along which pieces of
        the segmentation are joined) when it is acceptable, else the (placed) template."""
        if self.config.template_placement == "segmentation_surface" and seg_logits is not None:
            with torch.no_grad():
                surface = segmentation_surface(torch.sigmoid(seg_logits.detach()), self.config.surface_start_vertices,
                                               image, self.config.surface_bridge_voxels)
            if surface is not None:
                return surface
        return self.start_vertices(seg_logits), self.template_faces

    def deform(self, maps: list[torch.Tensor], seg_logits: torch.Tensor | None = None,
               image: torch.Tensor | None = None) -> tuple[list[StageMesh], StageMesh]:
        """Deform the template for one sample; maps: the five FEM levels of that sample (C, D, H, W);
        seg_logits: its finest segmentation logits (S, S, S), used by segmentation placement;
        image: its crop (S, S, S), used by the segmentation surface's gap bridging."""
        vertices, faces = self.start_mesh(seg_logits, image)
        topo = mesh_topology(faces, vertices.shape[0])
        record, last_disp = None, None
        first_vu = self.n_stages - self.config.vu_steps
        stages = []
        for k, (fsm, stage) in enumerate(zip(self.fsms, self.stages)):
            if k >= first_vu:
                if record is not None:
                    filtered = self._filter(vertices, last_disp, record)
                    vertices, topo = filtered.vertices, filtered.topo
                vertices, faces, record = uniform_unpool(vertices, topo)
                topo = mesh_topology(faces, vertices.shape[0])
            features = fsm([maps[i] for i in self.config.stage_levels[k]], vertices, topo)
            last_disp = stage(features, vertices, topo)
            vertices = vertices + last_disp
            stages.append(StageMesh(vertices, topo))
        final = self._filter(vertices, last_disp, record) if record is not None else stages[-1]
        return stages, final

    def forward(self, image: torch.Tensor, deform: bool = True) -> KidMeshOutput:
        """image (B, 1, S, S, S) z-scored crop -> KidMeshOutput. deform=False: the FEM only (no
        meshes: `stages` and `final` are empty lists), for a loss without reconstruction terms."""
        if image.dim() != 5 or image.shape[1] != 1:
            raise ValueError(f"expected an image batch (B, 1, S, S, S), got {tuple(image.shape)}")
        features, seg = self.fem(image)
        all_stages, finals = [], []
        for b in range(image.shape[0] if deform else 0):
            stages, final = self.deform([f[b] for f in features], seg[-1][b, 0], image[b, 0])
            all_stages.append(stages)
            finals.append(final)
        return KidMeshOutput(seg, all_stages, finals)


def build_model(config: ModelConfig, template: tuple | None = None) -> KidMeshNet:
    """A KidMeshNet with the given template (vertices, faces) or the default one for the config."""
    if template is None:
        template = load_template(config.template_vertices, projection=config.template_projection)
    v, f = template
    return KidMeshNet(config, torch.as_tensor(v), torch.as_tensor(f))
