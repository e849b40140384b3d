"""Where the shared KITTI sample frames are, for tests that use them (None when absent).

The repository's sibling folder `shared/data/kitti_samples` (CI clones the repo beside shared/), or
/work/shared/data/kitti_samples on the development machine.
"""

import os

_REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_CANDIDATES = (
    os.path.join(_REPO, os.pardir, "shared", "data", "kitti_samples"),
    os.path.join("/work", "shared", "data", "kitti_samples"),
)


def kitti_samples_dir():
    """The kitti_samples folder (holding training/), or None when it is not there."""
    for path in _CANDIDATES:
        if os.path.isdir(os.path.join(path, "training")):
            return os.path.normpath(path)
    return None
