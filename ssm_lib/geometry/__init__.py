"""Geometry of one aorta: meshes, ends, centerlines, the parent vessel, (xi, eta), geodesics, GSDF,
remeshing. Pure functions and small classes on numpy, scipy and pyvista: no files, no datasets, no
stage names."""
