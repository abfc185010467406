"""ssm_lib: statistical shape modelling of the thoracic aorta with its head vessels."""

__version__ = "0.1.0"
