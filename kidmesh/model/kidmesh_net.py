"""The whole KidMesh network: FEM -> (FSM -> DE stage, with vertex upsampling) x n -> mesh.

Order of one forward pass for one image (coarse to fine):
    mesh = template
    for each stage s:
        if s is one of the last `vu_steps` stages:
            vertex filter of the previous unpool (its new vertices have moved by now), then unpool
        features = FSM(FEM levels of stage s, mesh); mesh.vertices += DE_s(features, mesh)
        the stage's mesh is recorded (the reconstruction loss is taken on it)
    final vertex filter of the last unpool -> output mesh
The steps are methods of their own (`initial_state`, `stage_input`, `run_stage`, `output_mesh`)
so that the stage trainer (`kidmesh.train_deformation`) can run them on cached FEM maps.
With `normal_profile_voxels` each stage also gets its maps sampled along the vertex normals.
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
from kidmesh.model.graph import MeshTopology, mesh_topology, vertex_normals
from kidmesh.model.unet import UNet
from kidmesh.model.unpool import UnpoolRecord, filter_vertices, fraction_keep, two_sided_keep, uniform_unpool
from kidmesh.model.vertex_sampling import VertexSampling, sample_volume
from kidmesh.model.step_limits import unfolded_displacement, wall_distances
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
class DeformState:
    """The deformation between two stages: the mesh (vertices (V, 3) normalised, topology), the
    record of the last unpool (None before the first) and the last stage's displacement (V, 3)."""

    vertices: torch.Tensor
    topo: MeshTopology
    record: UnpoolRecord | None = None
    displacement: torch.Tensor | None = None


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
            bound = config.step_bound(k) * 2.0 / (s - 1)
            self.stages.append(DeformationStage(width, config.de_layers, config.displacement, bound,
                                                config.profile_width(k), config.de_normalization))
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
        state = self.initial_state(seg_logits, image)
        stages = []
        for k in range(self.n_stages):
            state = self.run_stage(k, maps, self.stage_input(k, state), image)
            stages.append(StageMesh(state.vertices, state.topo))
        return stages, self.output_mesh(state)

    def initial_state(self, seg_logits: torch.Tensor | None = None, image: torch.Tensor | None = None) -> DeformState:
        """The start mesh (`start_mesh`) as the state before the first stage."""
        vertices, faces = self.start_mesh(seg_logits, image)
        return DeformState(vertices, mesh_topology(faces, vertices.shape[0]))

    def stage_input(self, k: int, state: DeformState) -> DeformState:
        """The mesh stage k deforms: before each of the last `vu_steps` stages the previous
        unpool's vertex filter (if any), then a uniform unpool; else the state as it is."""
        if k < self.n_stages - self.config.vu_steps:
            return state
        vertices, topo = state.vertices, state.topo
        if state.record is not None:
            filtered = self._filter(vertices, state.displacement, state.record)
            vertices, topo = filtered.vertices, filtered.topo
        vertices, faces, record = uniform_unpool(vertices, topo)
        return DeformState(vertices, mesh_topology(faces, vertices.shape[0]), record, None)

    def run_stage(self, k: int, maps: list[torch.Tensor | None], state: DeformState,
                  image: torch.Tensor | None = None) -> DeformState:
        """Stage k on its input: features sampled from the FEM levels of the stage (maps: the
        five levels of one sample, coarse to fine; those the stage does not use may be None), the
        displacement added. image: the crop (S, S, S), sampled by the profile with `profile_image`."""
        c = self.config
        if not torch.is_grad_enabled() and self.stages[k].moves_nothing():
            # a stage with a zero head leaves the mesh as it is: skip its sampling and limits
            return DeformState(state.vertices, state.topo, state.record, torch.zeros_like(state.vertices))
        levels = [maps[i] for i in c.stage_levels[k]]
        features = self.fsms[k](levels, state.vertices, state.topo)
        normals = extra = None
        wall_fraction = c.wall_fraction(k)
        if c.displacement == "normal" or c.normal_profile_voxels or wall_fraction:
            normals = vertex_normals(state.vertices, state.topo.faces).detach()
        if c.normal_profile_voxels:
            if c.profile_image:
                if image is None:
                    raise ValueError("profile_image: the stage needs the crop itself")
                levels = levels + [image.unsqueeze(0)]
            extra = self.normal_profile(levels, state.vertices, normals)
        limits = None
        if wall_fraction:
            reach = self.stages[k].bound / wall_fraction
            inward, outward = wall_distances(state.vertices, state.topo.faces, normals, reach)
            limits = (-wall_fraction * inward, wall_fraction * outward)
        displacement = self.stages[k](features, state.vertices, state.topo, normals, extra, limits)
        if c.max_face_turn_deg or c.max_edge_fold_deg:
            displacement = unfolded_displacement(state.vertices, state.topo.faces, displacement,
                                                 c.max_face_turn_deg, c.max_edge_fold_deg)
        return DeformState(state.vertices + displacement, state.topo, state.record, displacement)

    def normal_profile(self, maps: list[torch.Tensor], vertices: torch.Tensor, normals: torch.Tensor) -> torch.Tensor:
        """maps (C_l, D, H, W) sampled at each vertex + t n for t in `normal_profile_voxels` (crop
        voxels) -> (V, T x sum C_l), offset-major."""
        voxel = 2.0 / (self.config.input_size - 1)
        t = torch.tensor(self.config.normal_profile_voxels, dtype=vertices.dtype, device=vertices.device) * voxel
        points = vertices.unsqueeze(1) + t.view(1, -1, 1) * normals.unsqueeze(1)
        samples = torch.cat([sample_volume(m.to(vertices.dtype), points) for m in maps], dim=-1)
        return samples.reshape(vertices.shape[0], -1)

    def output_mesh(self, state: DeformState) -> StageMesh:
        """The output after the last stage: the last unpool's vertex filter, if there was one."""
        if state.record is None:
            return StageMesh(state.vertices, state.topo)
        return self._filter(state.vertices, state.displacement, state.record)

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
