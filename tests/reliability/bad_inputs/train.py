"""Bad inputs of `kidmesh train`: bad patients sheets, bad cases, bad configurations, bad
checkpoints to resume from, bad options and outputs."""
from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import nibabel as nib
import numpy as np

from reliability_assets import grid_affine, write_sheet

from .common import CANNOT_CREATE, RNG_BYTES, Env, Setup, Stage, args_case, output_below_a_file, write_file

STAGE = Stage("train")
UNSAFE_ID = r"unsafe or empty patient id"


def train_argv(e: Env, data: Path, *extra: str, out: Path | None = None, config: Path | None = None) -> list[str]:
    return ["train", "--data", str(data), "--out", str(out or e.p("run")), "--config", str(config or e.assets.config),
            "--device", "cpu", "--no-progress", *extra]


def _data(e: Env, with_sheet: bool = True) -> Path:
    return e.assets.data_dir(e.p("data"), with_sheet=with_sheet)


def _checkpoint(e: Env) -> Path:
    """RUN/checkpoints/last.pt (its folder created), the file `--resume` reads."""
    last = e.p("run") / "checkpoints" / "last.pt"
    last.parent.mkdir(parents=True)
    return last


def _sheet_case(edit: Callable[[list[dict]], object], name: str = "patients.tsv"):
    """The three valid cases with a patients.tsv of their rows passed through `edit`."""
    def build(e: Env) -> Setup:
        data = _data(e, with_sheet=False)
        rows = [{"patient": f"p{k}", "stage": "pre", "image": f"p{k}/pre/image.nii.gz",
                 "mask": f"p{k}/pre/mask.nii.gz", "split": "train" if k < 2 else "val"} for k in range(3)]
        edit(rows)
        write_sheet(data / "patients.tsv", rows)
        return Setup(train_argv(e, data), name)
    return build


def _set(index: int, **cells: str) -> Callable[[list[dict]], None]:
    def edit(rows):
        rows[index].update(cells)
    return edit


STAGE.add("train-no-sheet", "data folder without patients.tsv",
          args_case(lambda e: train_argv(e, _data(e, with_sheet=False)), "patients.tsv"), 2,
          r"patients sheet not found")
STAGE.add("train-image-missing", "a sheet row whose image file does not exist",
          _sheet_case(_set(0, image="p0/pre/gone.nii.gz"), name="gone.nii.gz"), 2, r"not found|does not exist")
STAGE.add("train-id-dotdot", "patient id '../x'", _sheet_case(_set(0, patient="../x")), 2, UNSAFE_ID)
STAGE.add("train-id-semicolon", "patient id 'a;b'", _sheet_case(_set(0, patient="a;b")), 2, UNSAFE_ID)
STAGE.add("train-id-space", "patient id 'a b'", _sheet_case(_set(0, patient="a b")), 2, UNSAFE_ID)
STAGE.add("train-stage-unknown", "stage 'preop'", _sheet_case(_set(1, stage="preop")), 2, r"stage must be one of")
STAGE.add("train-side-unknown", "side 'both' in the sheet", _sheet_case(_set(0, side="both")), 2,
          r"side must be one of left, right")
STAGE.add("train-duplicate-row", "the same patient and stage twice",
          _sheet_case(lambda rows: rows.append(dict(rows[0]))), 2, r"duplicate row")
STAGE.add("train-no-train-split", "no row in split 'train'",
          _sheet_case(lambda rows: [r.update(split="val") for r in rows]), 2, r"no training cases|split")


@STAGE.case("train-sheet-no-header", "patients.tsv without the required columns", 2, r"missing column")
def _(e):
    data = _data(e, with_sheet=False)
    write_file(data / "patients.tsv", "p0 pre p0/pre/image.nii.gz\n")
    return Setup(train_argv(e, data), "patients.tsv")


@STAGE.case("train-mask-wrong-grid", "a mask on another grid (16^3) than its image", 2, r"does not match")
def _(e):
    data = _data(e)
    nib.save(nib.Nifti1Image(np.zeros((16, 16, 16), np.uint8) + np.pad(np.ones((4, 4, 4), np.uint8), 6),
                             grid_affine((16, 16, 16), 4.0)), data / "p0" / "pre" / "mask.nii.gz")
    return Setup(train_argv(e, data), "mask.nii.gz")


STAGE.add("train-config-missing", "--config file does not exist",
          args_case(lambda e: train_argv(e, _data(e), config=e.p("gone.yaml")), "gone.yaml"), 2,
          r"cannot read the configuration")


@STAGE.case("train-config-not-yaml", "--config that is not YAML", 2, r"not valid YAML")
def _(e):
    config = write_file(e.p("broken.yaml"), "model: {input_size: 32\n  train: [\n")
    return Setup(train_argv(e, _data(e), config=config), "broken.yaml")


@STAGE.case("train-config-stage-terms", "--config with the stage trainer's loss terms, without --stages-only", 2,
            r"stage trainer's loss terms.*--stages-only")
def _(e):
    import yaml
    tiny = yaml.safe_load(e.assets.config.read_text(encoding="utf-8"))
    tiny["loss"] = {"surface_distance": 1.0}
    config = write_file(e.p("stages.yaml"), yaml.safe_dump(tiny))
    return Setup(train_argv(e, _data(e), config=config), "stages.yaml")


@STAGE.case("train-resume-corrupt", "--resume with RUN/checkpoints/last.pt of random bytes", 2,
            r"corrupt|truncated|not a")
def _(e):
    write_file(_checkpoint(e), RNG_BYTES)
    return Setup(train_argv(e, _data(e), "--resume"), "last.pt")


@STAGE.case("train-resume-wrong-shapes", "--resume with a last.pt of another architecture", 2,
            r"do not fit|shape|mismatch|architecture")
def _(e):
    import torch    # heavy (seconds): only the cases that write checkpoints pay for it

    data = _data(e)
    record = torch.load(e.assets.wrong_shape_weights, weights_only=True)
    record.update(format="kidmesh-checkpoint-v1", optimizer={}, best=None, step=1, rng_torch=torch.get_rng_state())
    torch.save(record, _checkpoint(e))
    return Setup(train_argv(e, data, "--resume"), "last.pt")


STAGE.add("train-out-uncreatable", "--out below a regular file",
          output_below_a_file("run", lambda e, out: train_argv(e, _data(e), out=out)), 4, CANNOT_CREATE)
STAGE.add("train-max-steps-negative", "--max-steps -1",
          args_case(lambda e: train_argv(e, _data(e), "--max-steps=-1"), "--max-steps"), 2, r"--max-steps")
