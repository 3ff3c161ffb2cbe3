"""Surface -> flow: surface checks and repair, boundaries (caps, tags), volume meshing,
the finite-element solver (`cfd.fem`), post-processing and reports. Never imports `kidmesh`."""
