"""Taylor-Hood P2-P1 finite elements for steady Stokes and Navier-Stokes in scipy.sparse."""
