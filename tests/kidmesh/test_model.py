"""Shapes through every module of the network; the FSM's sampling and attention are exact."""
from __future__ import annotations

from pathlib import Path

import pytest
import torch

from kidmesh.model.config import ModelConfig, load_config
from kidmesh.model.unet import UNet
from kidmesh.model.vertex_sampling import VertexSampling, cosine_attention, cosine_attention_chunked, grid_offsets, sample_volume
from kidmesh.model.graph import GraphConv, mesh_topology, neighbour_mean, vertex_normals
from kidmesh.model.kidmesh_net import build_model
from kidmesh.model.deformation import DeformationStage
from kidmesh.templates import ellipsoid_template

ROOT = Path(__file__).resolve().parents[2]
TINY = dict(input_size=32, channels=(4, 8, 16, 32, 64))


def template_topo(n=162):
    v, f = ellipsoid_template(n)
    v = torch.as_tensor(v)
    return v, mesh_topology(torch.as_tensor(f), len(v))


def test_fem_levels_and_deep_supervision_shapes():
    fem = UNet((4, 8, 16, 32, 64))
    feats, seg = fem(torch.randn(2, 1, 32, 32, 32))
    assert [tuple(f.shape) for f in feats] == [(2, 64, 2, 2, 2), (2, 32, 4, 4, 4), (2, 16, 8, 8, 8),
                                               (2, 8, 16, 16, 16), (2, 4, 32, 32, 32)]
    assert [tuple(s.shape) for s in seg] == [(2, 1, 8, 8, 8), (2, 1, 16, 16, 16), (2, 1, 32, 32, 32)]
    with pytest.raises(ValueError, match="divisible by 16"):
        fem(torch.randn(1, 1, 24, 24, 24))


def test_sample_volume_follows_the_normalised_convention():
    # volume value = array index along axis 1; normalised n1 = 2 i1 / (S - 1) - 1.
    s = 9
    vol = torch.arange(s, dtype=torch.float64).reshape(1, 1, s, 1).expand(1, s, s, s).contiguous()
    pts = torch.tensor([[0.0, -1.0, 0.5], [0.3, 0.25, -0.7], [0.0, 1.0, 0.0], [0.0, 2.0, 0.0]], dtype=torch.float64)
    out = sample_volume(vol, pts)[:, 0]
    torch.testing.assert_close(out, torch.tensor([0.0, 5.0, 8.0, 8.0], dtype=torch.float64))  # border clamps


def test_graph_conv_uses_only_neighbours():
    v, topo = template_topo(56)
    x = torch.zeros(len(v), 2)
    x[0] = 1.0
    m = neighbour_mean(x, topo)
    nbrs = set(topo.dst[topo.src == 0].tolist())
    nonzero = set(torch.nonzero(m[:, 0]).squeeze(1).tolist())
    assert nonzero == nbrs
    assert GraphConv(2, 5)(x, topo).shape == (56, 5)


def test_cosine_attention_linear_form_equals_explicit_rows():
    gen = torch.Generator().manual_seed(0)
    f = torch.relu(torch.randn(700, 12, generator=gen, dtype=torch.float64))
    torch.testing.assert_close(cosine_attention(f), cosine_attention_chunked(f, chunk=128), rtol=1e-10, atol=1e-12)
    # Identical features: every row of A is uniform, g_m = mean_n f_n = f.
    same = torch.ones(50, 4, dtype=torch.float64)
    torch.testing.assert_close(cosine_attention(same), same)


@pytest.mark.parametrize("neighbourhood,attention,init", [("learned", "cosine", "grid"), ("fixed_grid", "none", "grid"),
                                                           ("none", "multihead", "grid"), ("learned", "cosine", "zero")])
def test_fsm_shapes_and_initial_grid(neighbourhood, attention, init):
    v, topo = template_topo()
    maps = [torch.randn(16, 8, 8, 8), torch.randn(8, 16, 16, 16)]
    fsm = VertexSampling(24, [8, 16], neighbourhood, init, attention=attention)
    out = fsm(maps, v, topo)
    assert out.shape == (len(v), 24) and torch.isfinite(out).all()
    if neighbourhood != "none":
        expected = grid_offsets(2.0 / 15) if init == "grid" else torch.zeros(27, 3)
        torch.testing.assert_close(fsm.base_offsets, expected)
    out.sum().backward()


def test_de_stage_is_zero_initialised():
    v, topo = template_topo()
    stage = DeformationStage(16)
    d = stage(torch.randn(len(v), 16), v, topo)
    assert d.shape == (len(v), 3) and float(d.detach().abs().max()) == 0.0


def test_whole_model_shapes_and_stage_counts():
    cfg = ModelConfig(**TINY, vu_steps=2)
    model = build_model(cfg)
    # Make the heads move every vertex (so the filter keeps some) and check the count flow.
    torch.manual_seed(0)
    for stage in model.stages:
        torch.nn.init.normal_(stage.head.weight, std=0.05)
    out = model(torch.randn(1, 1, 32, 32, 32))
    counts = [s.vertices.shape[0] for s in out.stages[0]]
    assert counts[:3] == [162, 162, 162] and counts[3] == 642
    assert 642 <= counts[4] <= 642 + 3 * 1280 // 2 + 1
    final = out.final[0]
    assert final.faces.shape[0] == 2 * final.vertices.shape[0] - 4
    assert len(out.seg_logits) == 3


def test_single_stage_ablation_and_config_errors():
    cfg = ModelConfig(**TINY, stage_levels=[[0, 1, 2, 3, 4]], vu_steps=0, attention="none")
    model = build_model(cfg)
    out = model(torch.randn(1, 1, 32, 32, 32))
    assert len(out.stages[0]) == 1 and out.final[0].vertices.shape == (162, 3)
    with pytest.raises(Exception, match="vu_steps"):
        ModelConfig(**TINY, vu_steps=5).validate()
    with pytest.raises(Exception, match="template_vertices"):
        ModelConfig(template_vertices=100).validate()


@pytest.mark.parametrize("name", sorted(str(p.relative_to(ROOT / "configs")) for p in (ROOT / "configs").rglob("*.yaml")))
def test_shipped_configs_build(name):
    cfg = load_config(ROOT / "configs" / name)
    model = build_model(cfg.model)
    n_params = sum(p.numel() for p in model.parameters())
    assert n_params > 10_000
    if name.endswith("paper128.yaml"):
        assert cfg.model.input_size == 128 and tuple(cfg.model.channels) == (16, 32, 64, 128, 256)


def test_graph_layers_behave_the_same_in_training_and_evaluation():
    from kidmesh.model.graph import GraphConvBlock

    v, topo = template_topo()
    block = GraphConvBlock(5, 7)
    x = torch.randn(len(v), 5)
    block.train()
    a = block(x, topo)
    block(x + 3.0, topo)           # another mesh in between must not change the next result
    block.eval()
    torch.testing.assert_close(block(x, topo), a)
    assert not any(k.endswith("running_mean") for k in block.state_dict())


def test_normal_displacement_is_bounded_and_along_the_normals():
    from kidmesh.model.graph import vertex_normals

    v, topo = template_topo()
    stage = DeformationStage(16, displacement="normal", bound=0.05)
    normals = vertex_normals(v, topo.faces)
    assert float(stage(torch.randn(len(v), 16), v, topo, normals).abs().max()) == 0.0     # zero head
    torch.nn.init.normal_(stage.head.weight, std=10.0)
    d = stage(torch.randn(len(v), 16), v, topo, normals).detach()
    assert float(d.norm(dim=1).max()) <= 0.05 + 1e-7
    torch.testing.assert_close(torch.linalg.cross(d, normals, dim=1), torch.zeros_like(d), atol=1e-6, rtol=0)
    with pytest.raises(ValueError, match="normals"):
        stage(torch.randn(len(v), 16), v, topo)


def test_stages_with_normal_profiles_run_step_by_step_as_the_whole_pass():
    cfg = ModelConfig(**TINY, stage_levels=[[3, 4], [4]], vu_steps=1, displacement="normal",
                      step_bound_voxels=(0.5, 0.25), normal_profile_voxels=(-1.0, 0.0, 1.0), profile_image=True)
    model = build_model(cfg)
    torch.manual_seed(0)
    for stage in model.stages:
        torch.nn.init.normal_(stage.head.weight, std=0.5)
    assert model.stages[0].blocks[0].conv.self_linear.in_features == 12 + 3 * 13      # no coordinates
    image = torch.randn(1, 1, 32, 32, 32)
    with torch.no_grad():
        out = model(image)
        features, seg = model.fem(image)
        maps = [None, None, None] + [f[0] for f in features[3:]]
        state = model.initial_state(seg[-1][0, 0], image[0, 0])
        start = state.vertices
        for k in range(2):
            state = model.run_stage(k, maps, model.stage_input(k, state), image[0, 0])
    torch.testing.assert_close(state.vertices, out.stages[0][-1].vertices)
    first = out.stages[0][0].vertices - start
    voxel = 2.0 / 31
    assert 0 < float(first.norm(dim=1).max()) <= 0.5 * voxel + 1e-6
    assert out.stages[0][1].vertices.shape[0] > start.shape[0]            # unpooled before stage 2


def test_the_wall_limit_can_differ_by_stage():
    """wall_step_fraction: one value or one per stage; a stage at 0 has no wall limit, a tiny one
    holds its step to a tiny share of the distance to the opposite wall."""
    from kidmesh.model.config import config_from_dict
    base = dict(TINY, stage_levels=[[3, 4], [4]], vu_steps=0, displacement="normal", step_bound_voxels=(0.5,))
    cfg = ModelConfig(**base, wall_step_fraction=(0.0, 0.2)).validate()
    assert (cfg.wall_fraction(0), cfg.wall_fraction(1)) == (0.0, 0.2)
    assert config_from_dict({"model": {**base, "wall_step_fraction": 0.15}}).model.wall_step_fraction == (0.15,)
    for bad in ((0.1, 0.1, 0.1), (0.6,), (-0.1, 0.1)):
        with pytest.raises(Exception, match="wall_step_fraction"):
            ModelConfig(**base, wall_step_fraction=bad).validate()
    steps = {}
    image = torch.randn(1, 1, 32, 32, 32)
    for fractions in ((0.0, 0.0), (1e-3, 0.0)):
        torch.manual_seed(0)
        model = build_model(ModelConfig(**base, wall_step_fraction=fractions).validate())
        for stage in model.stages:
            torch.nn.init.normal_(stage.head.weight, std=5.0)
        with torch.no_grad():
            features, seg = model.fem(image)
            maps = [f[0] for f in features]
            start = model.initial_state(seg[-1][0, 0], image[0, 0])
            state = model.run_stage(0, maps, start, image[0, 0])
        normals = vertex_normals(start.vertices, start.topo.faces)
        steps[fractions] = -(state.displacement * normals).sum(dim=1).clamp(max=0.0)     # inward steps
    voxel = 2.0 / 31
    assert float(steps[(0.0, 0.0)].max()) > 0.2 * voxel                # unlimited: inward steps near the bound
    assert float(steps[(1e-3, 0.0)].max()) < 1e-3 * 2 * 3 ** 0.5        # 1e-3 of a wall inside the crop cube


def test_a_zero_head_stage_is_skipped_at_inference_with_the_same_output():
    """Under no_grad a stage whose head is zero is not run (no sampling, no wall rays); the mesh
    is the same as when it runs, and with gradients on it runs (its head must learn)."""
    cfg = ModelConfig(**TINY, stage_levels=[[3, 4], [4]], vu_steps=1, displacement="normal",
                      step_bound_voxels=(0.5, 0.25), wall_step_fraction=(0.2,)).validate()
    model = build_model(cfg)
    torch.manual_seed(0)
    torch.nn.init.normal_(model.stages[0].head.weight, std=0.5)
    assert not model.stages[0].moves_nothing() and model.stages[1].moves_nothing()
    image = torch.randn(1, 1, 32, 32, 32)
    calls = []
    original = model.fsms[1].forward
    model.fsms[1].forward = lambda *a, **k: calls.append(1) or original(*a, **k)
    with torch.no_grad():
        skipped = model(image).final[0].vertices
    assert calls == []
    run = model(image).final[0].vertices.detach()
    assert calls == [1]
    torch.testing.assert_close(skipped, run, rtol=0, atol=0)


def test_new_model_keys_are_checked():
    for bad in ({"displacement": "sideways"}, {"de_normalization": "layer"}, {"step_bound_voxels": (0.5, 0.5)}, {"step_bound_voxels": (0.0,)},
                {"normal_profile_voxels": (40.0,)}, {"profile_image": True}):
        with pytest.raises(Exception):
            ModelConfig(**TINY, **bad).validate()
    cfg = ModelConfig(**TINY)
    assert cfg.displacement == "free" and cfg.profile_width(0) == 0 and cfg.step_bound(4) == 0.5
