"""Files and the data model: mesh files in and out, and the labelled xarray datasets (CF ragged
meshes, dense shapes) the registry stores."""
