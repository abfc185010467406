"""Statistics over a remeshed cohort: alignment (GPA), the shape model, its evaluation and the
generation of new shapes. Arrays in, arrays out; no files, no registry, no stage names."""

#: the features of every shape vertex, in this order (all mm): coordinates and the GSDF
FEATURES = ("x", "y", "z", "gsdf")
