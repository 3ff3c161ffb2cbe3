"""Timings of the KidMesh network (rerunnable; figures go to benchmarks/results_network.md).

    .venv/bin/python benchmarks/bench_network.py [--threads 1] [--repeats 3] [--weights RUN/best.pt]
                                                 [--volume IMG] [--device cpu|cuda] [--skip-paper]

Measures, on one device:
  1. CPU configuration (configs/experiments/cpu64.yaml): inference per volume including reading-free
     preprocessing (crop, resample, z-score), the network and the mapping to world mm and the
     surface checks (`reconstruct_kidmesh`), against the classical voxel pipeline on the same
     volume (`kidmesh.classical.classical_reconstruct_with_info`: threshold, morphology,
     smoothing, marching cubes) as a ratio;
  2. one training step of the CPU configuration (forward, all losses, backward, Adam);
  3. one forward pass of the paper's configuration (configs/experiments/paper128.yaml, 128^3).
Without --weights, untrained networks are used whose displacement heads are given small
random weights and whose vertex filter is off (an untrained network's filter drops almost every
new vertex, which would make the timing unrepresentatively cheap): an upper bound, every stage
at its full unpooled size. Prints one JSON record.
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _phantom_volume():
    from kidmesh.phantom.cohort import PhantomConfig, make_patient

    case = make_patient(1, 0, PhantomConfig(size=128, voxel_mm=1.0))["pre"]
    from kidmesh.volume_io import Volume

    return Volume(case.image.astype(np.float32), case.affine), case.mask


def _perturbed(model, seed=0):
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for stage in model.stages:
            stage.head.weight.normal_(0.0, 0.02, generator=gen)
    return model


def _write_untrained(config_path: Path, folder: Path) -> Path:
    from kidmesh.model.config import load_config
    from kidmesh.model.kidmesh_net import build_model
    from kidmesh.checkpoint import weights_record, write_weights

    cfg = load_config(config_path)
    cfg.model.vertex_filter = "none"
    model = _perturbed(build_model(cfg.model))
    path = folder / "untrained.pt"
    write_weights(path, weights_record(model, cfg, 0, {}))
    return path


def _time(fn, repeats: int) -> list[float]:
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--weights", type=Path, default=None)
    ap.add_argument("--volume", type=Path, default=None)
    ap.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    ap.add_argument("--skip-paper", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    from kidmesh.classical import classical_reconstruct_with_info
    from kidmesh.infer import reconstruct_kidmesh
    from kidmesh.volume_io import read_volume
    from kidmesh.losses import GoldMesh, kidmesh_loss, pseudo_gold
    from kidmesh.model.config import load_config
    from kidmesh.model.kidmesh_net import build_model

    sync = torch.cuda.synchronize if args.device == "cuda" else (lambda: None)
    record = {"machine": platform.platform(), "processor": platform.processor(), "threads": args.threads,
              "device": args.device if args.device == "cpu" else torch.cuda.get_device_name(0),
              "torch": torch.__version__, "date_utc": time.strftime("%Y-%m-%d %H:%M", time.gmtime())}
    if args.volume is not None:
        volume, mask = read_volume(args.volume), None
    else:
        volume, mask = _phantom_volume()
    record["volume_shape"] = list(volume.shape)
    with tempfile.TemporaryDirectory() as tmp:
        weights = args.weights or _write_untrained(ROOT / "configs" / "experiments" / "cpu64.yaml", Path(tmp))
        reconstruct_kidmesh(volume, weights, args.device, log=lambda m: None)      # warm-up + model load
        infos = []

        def kid():
            infos.append(reconstruct_kidmesh(volume, weights, args.device, log=lambda m: None)[2])
            sync()

        t_kid = _time(kid, args.repeats)
        t_cls = _time(lambda: classical_reconstruct_with_info(volume, 1.0, 128, None), args.repeats)
        record["cpu64_inference_s"] = {"median": float(np.median(t_kid)), "all": t_kid,
                                       "network_s": float(np.median([i["seconds"]["network"] for i in infos])),
                                       "preprocess_s": float(np.median([i["seconds"]["preprocess"] for i in infos])),
                                       "vertices": infos[-1]["n_vertices"], "weights": str(args.weights or "untrained")}
        record["classical_inference_s"] = {"median": float(np.median(t_cls)), "all": t_cls}
        record["ratio_kidmesh_over_classical"] = float(np.median(t_kid) / np.median(t_cls))

    # Training step of the CPU configuration on a 64^3 ellipsoid crop.
    cfg = load_config(ROOT / "configs" / "experiments" / "cpu64.yaml")
    dev = torch.device(args.device)
    model = _perturbed(build_model(cfg.model)).to(dev).train()
    opt = torch.optim.Adam(model.parameters(), lr=cfg.train.learning_rate)
    s = cfg.model.input_size
    g = (np.arange(s) - (s - 1) / 2) * 2 / (s - 1)
    x, y, z = np.meshgrid(g, g, g, indexing="ij")
    m = ((x / 0.45) ** 2 + (y / 0.3) ** 2 + (z / 0.25) ** 2 <= 1).astype(np.uint8)
    v, _, n = pseudo_gold(m)
    gold = [GoldMesh(torch.as_tensor(v), torch.as_tensor(n)).to(dev)]
    image = torch.as_tensor(2.0 * m - 1, dtype=torch.float32)[None, None].to(dev)
    target = torch.as_tensor(m, dtype=torch.float32)[None, None].to(dev)

    def step():
        loss, _ = kidmesh_loss(model(image), target, gold, cfg.loss)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sync()

    step()
    t_step = _time(step, args.repeats)
    record["cpu64_train_step_s"] = {"median": float(np.median(t_step)), "all": t_step}

    if not args.skip_paper:
        pcfg = load_config(ROOT / "configs" / "experiments" / "paper128.yaml")
        pcfg.model.vertex_filter = "none"
        pmodel = _perturbed(build_model(pcfg.model)).to(dev).eval()
        img = torch.randn(1, 1, 128, 128, 128, device=dev)

        def fwd():
            with torch.no_grad():
                out = pmodel(img)
            sync()
            return out

        fwd()
        t_fwd = _time(fwd, max(1, args.repeats - 1))
        record["paper128_forward_s"] = {"median": float(np.median(t_fwd)), "all": t_fwd,
                                        "final_vertices": int(fwd().final[0].vertices.shape[0])}
    print(json.dumps(record, indent=2))


if __name__ == "__main__":
    main()
