"""scnet-sfm: SC-Net learned outlier rejection for COLMAP."""

# Load the system zlib before anything imports pycolmap: pycolmap 4.2.1's _core exports zlib-ng
# symbols, and when libz.so.1 is first loaded as _core's dependency its internal calls bind to
# them, which corrupts the heap of every later zlib user (matplotlib PNGs, gzip, zlib itself).
import zlib  # noqa: F401

__version__ = "0.1.0"
