"""Simulation-ready cases from whole-aorta surfaces: caps and face labels (:mod:`.caps`), volume
meshes (:mod:`.volume`), boundary conditions (:mod:`.boundary`), independent checks
(:mod:`.checks`) and the case folder (:mod:`.case`). This layer may import geometry, shape and
the scientific stack with gmsh; never the pipeline, the registry or the CLI."""
