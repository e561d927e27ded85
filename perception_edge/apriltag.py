"""The AprilTag 3 library (``pupil-apriltags``) in this project's conventions.

``AprilTag3().detect_quads(gray)`` -> list of (tag_id, quad) with quad (4,2) TL TR BR BL, pixel
centres at integer coordinates [px] (common/tags.py, OpenCV, the intrinsics). The library reports
TR TL BL BR with pixel *corners* at integers, so its corners are re-ordered and shifted by -0.5 px.

Settings: full resolution (``quad_decimate`` 2 misses many tags under ~25 px: realistic corpus
recall 0.65 instead of 0.83 on an earlier draw of the corpus), the library's own edge refinement,
one thread (the edge leaves the other core to the robot).

The binding stores ``int(decode_sharpening)``, so its 0.25 acts as 0, for ours and for the reference
alike. Setting the C field to 0.25 (``tag_detector_ptr.contents.decode_sharpening``) raised recall on
the realistic corpus from 0.927 to 0.944, but the extra tags are the hardest ones and push our p99
corner error (0.446 px) just above the stock library's (0.441 px, which does not find them): not
done, pending a corner comparison on the tags both find.

pupil-apriltags 1.0.4's ``Detector.__del__`` frees the tag family before the detector that still
refers to it (a known bug of the binding, fixed that way in a sibling binding); here it crashed
``sightline bench perception`` with a segmentation fault in ``__del__`` when its detectors were freed
(not reproduced by small scripts: it depends on the heap). :class:`AprilTag3` frees them in the
library's own order: the detector, then the family.
"""

from __future__ import annotations

import numpy as np
from pupil_apriltags import Detector

FAMILY = "tag36h11"
SETTINGS = {
    "nthreads": 1,
    "quad_decimate": 1.0,
    "quad_sigma": 0.0,
    "refine_edges": 1,
    "decode_sharpening": 0.25,
}
_ORDER = [1, 0, 3, 2]  # library TR TL BL BR -> TL TR BR BL


def to_project_quad(corners) -> np.ndarray:
    """Library corners (4,2) -> TL TR BR BL with pixel centres at integers [px]."""
    return np.asarray(corners, dtype=np.float64)[_ORDER] - 0.5


class AprilTag3(Detector):
    """One tag36h11 detector of the AprilTag 3 library (not thread-safe: one per thread)."""

    def __init__(self, **overrides):
        super().__init__(families=FAMILY, **{**SETTINGS, **overrides})

    def detect_quads(self, gray: np.ndarray) -> list[tuple[int, np.ndarray]]:
        """(tag_id, quad (4,2) [px]) of every tag decoded in a uint8 grey image (H, W)."""
        if gray.ndim != 2 or min(gray.shape) < 8:
            return []
        dets = self.detect(np.ascontiguousarray(gray, dtype=np.uint8))
        return [(int(d.tag_id), to_project_quad(d.corners)) for d in dets]

    def __del__(self):
        ptr = getattr(self, "tag_detector_ptr", None)
        if ptr is None:
            return
        self.tag_detector_ptr = None
        self.libc.apriltag_detector_destroy.restype = None
        self.libc.apriltag_detector_destroy(ptr)  # the detector first: it still refers to the family
        for family, tf in self.tag_families.items():
            destroy = getattr(self.libc, f"{family}_destroy")
            destroy.restype = None
            destroy(tf)
