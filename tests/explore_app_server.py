"""Test support: serve the trame explorer for a model netCDF file (run as a subprocess by
tests/test_explorer.py): ``python explore_app_server.py MODEL.nc PORT [EXPORT_DIR]``. Once it
listens it prints ``ready URL`` (the page's address with the launch secret)."""

from __future__ import annotations

import sys

import xarray as xr

from ssm_lib.viz.explore_app import serve

if __name__ == "__main__":
    model_path, port = sys.argv[1], int(sys.argv[2])
    kw = {"export_dir": sys.argv[3]} if len(sys.argv) > 3 else {}
    sys.argv = sys.argv[:1]  # trame parses the command line too
    with xr.open_dataset(model_path) as ds:
        model = ds.load()
    serve(model, "127.0.0.1", port, on_ready=lambda url: print(f"ready {url}", flush=True), **kw)
