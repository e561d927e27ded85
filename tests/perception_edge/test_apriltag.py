"""perception_edge/apriltag.py: the AprilTag 3 library in this project's corner convention; freeing it is safe."""

from __future__ import annotations

import subprocess
import sys

import numpy as np

from common.scenario import PerceptionSpec
from perception_edge.apriltag import AprilTag3
from perception_edge.render import TagRenderer
from perception_edge.scene import PlacedTag, facing_rotation, world_message
from perception_edge.synthetic import tag_visibility
from perception_edge.world import parse_world


def test_corners_are_tl_tr_br_bl_with_pixel_centres_at_integers():
    view = parse_world(
        world_message([PlacedTag(7, 0.1, (0.05, -0.03, 0.9), facing_rotation(0.3, -0.2, 0.6))])
    )
    truth = tag_visibility(view)[0].corners_px
    image = TagRenderer(PerceptionSpec(image_noise=1.0), seed=4).render(view)
    ((tag_id, quad),) = AprilTag3().detect_quads(image)
    assert tag_id == 7
    err = np.linalg.norm(quad - truth, axis=1)
    assert err.max() < 0.15  # without the -0.5 px shift every corner would be ~0.7 px off
    assert AprilTag3().detect_quads(np.zeros((4, 4), np.uint8)) == []  # too small: nothing, no error


def test_freeing_several_detectors_does_not_crash():
    # AprilTag3 frees the detector before the family (the binding's own destructor does the reverse,
    # which crashed the perception bench once); a crash here would kill the child process
    code = (
        "import gc, numpy as np\n"
        "from perception_edge.apriltag import AprilTag3\n"
        "for _ in range(4):\n"
        "    d = AprilTag3(); d.detect_quads(np.full((64, 64), 128, np.uint8)); del d; gc.collect()\n"
        "print('ok')\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.strip() == "ok", (r.returncode, r.stderr[-500:])
