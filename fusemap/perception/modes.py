"""The pipeline's modes and the branches each needs: numpy-free, so that a service which only
reads a mode (the mapper) needs none of perception's dependencies."""

MODES = ("3d", "2d", "depthseg+2d", "fused", "fused+propsel")
BRANCHES = {"3d": ("detector3d",), "2d": ("detector2d",), "depthseg+2d": ("detector2d",),
            "fused": ("detector2d", "detector3d"), "fused+propsel": ("detector2d", "detector3d")}


def selects_proposals(mode: str) -> bool:
    """Whether ``mode`` runs proposal selection (3D proposals need a 2D proposal's confirmation)."""
    return mode == "fused+propsel"
