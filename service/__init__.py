"""AMR point cloud registration: the torch-free runtime.

Everything under `service` runs on numpy, scipy, onnxruntime and open3d only;
the torch training side lives in `export` and imports from here, never the
other way round.
"""

__version__ = "0.1.0"
