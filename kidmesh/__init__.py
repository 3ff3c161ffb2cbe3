"""KidMesh: MRU image -> smooth, watertight surface of the urine-filled collecting system.

Image-to-surface code lives here (io, preprocess, phantom, model/, losses, train, infer,
templates, baseline, metrics). It never imports `cfd`; the command line (`kidmesh.cli`) is
the one place where both meet.
"""
__version__ = "0.1.0"
