"""FuseMap: semantic object maps from RGB-D streams by fusing 2D and 3D detection."""

__version__ = "0.1.0"
