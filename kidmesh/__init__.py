"""KidMesh: MRU image -> smooth, watertight surface of the urine-filled collecting system.

Image-to-surface code lives here (volume_io, preprocess, locate, phantom/, model/, start_mesh/,
losses, dataset, train, checkpoint, infer, templates, classical, metrics). It never imports `cfd`; the command line (`kidmesh.cli`) is
the one place where both meet.
"""
from pathlib import Path

__version__ = "0.1.0"
#: Files that ship with the package: the network weights, their checksum and model card, templates.
ASSET_DIR = Path(__file__).resolve().parent / "assets"
#: The shipped weights of the learned kidney locator (`kidmesh.learned_locator`).
SHIPPED_LOCATOR = ASSET_DIR / "kidmesh_locator.pt"
