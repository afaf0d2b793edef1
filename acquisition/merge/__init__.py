"""The whole object (issue 21): faces registered and merged into one closed, coloured model.

Open3D is imported only when a merge runs (``import acquisition.merge`` stays light).
"""

from .clouds import FaceCloud, heightmap_cloud, load_face
from .poses import POSES, Pose, named_rotation
from .run import MergeConfig, MergeResult, merge

__all__ = [
    "FaceCloud",
    "heightmap_cloud",
    "load_face",
    "POSES",
    "Pose",
    "named_rotation",
    "MergeConfig",
    "MergeResult",
    "merge",
]
