"""The HDF5 chunk cache of the netCDF files a cohort stage streams (stages 07-09).

netCDF keeps a cache of decompressed chunks for every variable of every open file: 64 MB by
default. A stage that reads or writes a cohort array one sample (one chunk) at a time passes
each chunk once per sweep, so the cache never serves a chunk twice, but it fills: 64 MB more of
the kernel's memory for each cohort-sized variable read or written, once the cohort passes
64 MB (N = 200 on the 100 x 100 grid). Measured on the benchmark's remesh files, reading with
stage 08's GPA and writing its output (peak RSS of the process): 216 and 291 MB at N = 96 and
384 with netCDF's default, 167 and 171 MB with a 4 MB cache."""

from __future__ import annotations

#: bytes of HDF5 chunk cache per variable (a dozen of the grid's 320 kB per-sample chunks)
CHUNK_CACHE_BYTES = 4 * 2**20


def limit_chunk_cache(nbytes: int = CHUNK_CACHE_BYTES) -> None:
    """Use an HDF5 chunk cache of ``nbytes`` per variable for every netCDF file this process
    opens or creates from now on (netCDF4's process-wide default)."""
    import netCDF4

    _, nelems, preemption = netCDF4.get_chunk_cache()
    netCDF4.set_chunk_cache(int(nbytes), nelems, preemption)
