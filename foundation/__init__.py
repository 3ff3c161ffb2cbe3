"""Shared bottom layer of KidMesh: error types, atomic file output, provenance, surface checks.

`kidmesh` (image -> surface) and `cfd` (surface -> flow) both import this package and never
each other; they meet only in the command-line module and the workflow.
"""
