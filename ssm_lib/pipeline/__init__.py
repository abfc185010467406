"""The pipeline: the stage table, the per-stage steps that turn library results into datasets,
the runner, the registry, the notebooks' context and the per-sample parallel work."""
