"""Reading VTK-family files without VTK's multi-line console errors: a corrupt file reads as
empty (or raises), and the caller reports it in one line naming the file."""
from __future__ import annotations

import warnings
from pathlib import Path

import pyvista as pv
from vtkmodules.vtkCommonCore import vtkObject


def quiet_read(path: str | Path):
    """`pyvista.read(path)` with VTK's warning and error display switched off."""
    previous = vtkObject.GetGlobalWarningDisplay()
    vtkObject.GlobalWarningDisplayOff()
    try:
        with pv.vtk_verbosity("off"), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return pv.read(str(path))
    finally:
        vtkObject.SetGlobalWarningDisplay(previous)
