"""piv3etl: raw multi-camera captures (Canon 5D IV, Huawei P20, ZED) → Zarr v3 arrays + Delta Lake manifests.

The package is the library: pure functions and small classes with IO at the edges. Orchestration (Prefect, Dask)
lives in the separate top-level ``flows`` package and is never imported from here.
"""

__version__ = "0.2.0"

# Bumped whenever a change alters what ingest writes for the same input and parameters; part of every cache key,
# so a rerun after such a change recomputes (and a rerun without one recomputes nothing).
PIPELINE_VERSION = "1"

__all__ = ["__version__", "PIPELINE_VERSION"]
