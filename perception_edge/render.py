"""Camera emulator: the eye-in-hand grey image of the tags, from a world message.

Each tag is its real tag36h11 pattern (``cv2.aruco.generateImageMarker``: 8x8 cells, black border
included) inside a white quiet zone of one cell, warped with the exact plane homography

    H_image_texture = K [r1 r2 t] A^-1,   A: tag plane (X, Y) [m] -> texture pixels,
    A = [[N/S, 0, N/2 - 1/2], [0, -N/S, N/2 - 1/2], [0, 0, 1]]   (S printed side [m], N texture px)

into the tag's bounding box (``warpPerspective`` with BORDER_TRANSPARENT = the mask: pixels that map
outside the texture keep what is behind). Pixel centres are at integer coordinates on both sides (the
OpenCV convention of the intrinsics), so the black-square corners land exactly on K-projected truth.
Tags are painted far to near (centre depth): nearer tags hide farther ones. A tag seen from behind is
drawn as a plain grey plate (it still occludes). The texture is regenerated at a cell size no larger than
the tag's on-screen cell size along its most foreshortened side (mip-level choice), so that bilinear
sampling never draws an edge sharper than a pixel (no aliasing).

Lens: a camera with distortion (OpenCV model) is rendered as its ideal image on a larger canvas and
warped through the lens (lens.py), so the detector sees curved edges as a real camera would.

Sensor model, in camera order: Gaussian blur (optics, sigma ``blur_px``) -> x exposure (saturating
at 255: an over-exposed white quiet zone clips the edge ramp and biases corners inwards, as in a real
camera) -> additive Gaussian read noise (std ``image_noise`` grey levels; from a bank of
pre-drawn seeded noise fields, since drawing 1 M normals costs ~8 ms a frame) -> uint8.
"""

from __future__ import annotations

import cv2
import numpy as np

from common.scenario import PerceptionSpec
from common.tags import QUIET_CELLS, TAG_CELLS
from perception_edge.lens import LensWarp
from perception_edge.world import CameraTag, WorldView

ARUCO_DICT = cv2.aruco.DICT_APRILTAG_36h11
PRINTED_CELLS = TAG_CELLS + 2 * QUIET_CELLS  # 10 cells across the printed tag
NEAR_M = 0.02  # tags with a printed corner nearer than this are not drawn (no near-plane clipping) [m]
BACK_GREY = 110  # grey level of a tag plate seen from behind
NOISE_BANK = 4  # pre-drawn noise fields
MAX_CELL_PX = 64  # texture cell size cap [px]


class TagRenderer:
    """Renders WorldViews to uint8 grey images (H, W) at the view's intrinsics."""

    def __init__(self, spec: PerceptionSpec | None = None, seed: int = 0):
        self.spec = spec or PerceptionSpec()
        self.rng = np.random.default_rng(seed)
        self._seed = seed
        self._dictionary = cv2.aruco.getPredefinedDictionary(ARUCO_DICT)
        self._textures: dict[tuple[int, int], np.ndarray] = {}
        self._backgrounds: dict[tuple[int, int], np.ndarray] = {}
        self._noise: dict[tuple[int, int], list[np.ndarray]] = {}
        self._lens: LensWarp | None = None

    # -- assets --------------------------------------------------------------------------------------
    def texture(self, tag_id: int, cell_px: int) -> np.ndarray:
        """The printed tag (pattern + white quiet zone), ``PRINTED_CELLS * cell_px`` square, uint8."""
        key = (tag_id, cell_px)
        tex = self._textures.get(key)
        if tex is None:
            marker = cv2.aruco.generateImageMarker(
                self._dictionary, tag_id, TAG_CELLS * cell_px, borderBits=1
            )
            q = QUIET_CELLS * cell_px
            tex = cv2.copyMakeBorder(marker, q, q, q, q, cv2.BORDER_CONSTANT, value=255)
            if len(self._textures) > 256:
                self._textures.clear()
            self._textures[key] = tex
        return tex

    def background(self, width: int, height: int) -> np.ndarray:
        """A fixed textured background: smooth blobs (60..190) plus fine grain, uint8."""
        key = (width, height)
        bg = self._backgrounds.get(key)
        if bg is None:
            rng = np.random.default_rng(self._seed + 1)
            coarse = rng.uniform(60, 190, size=(max(2, height // 40), max(2, width // 40))).astype(np.float32)
            bg = cv2.resize(coarse, (width, height), interpolation=cv2.INTER_CUBIC)
            mid = cv2.resize(
                rng.normal(0, 12, size=(height // 6, width // 6)).astype(np.float32), (width, height)
            )
            bg = np.clip(bg + mid, 0, 255).astype(np.uint8)
            self._backgrounds = {key: bg}  # one image size at a time: a size change frees the old assets
        return bg

    def _noise_field(self, width: int, height: int) -> np.ndarray:
        bank = self._noise.get((width, height))
        if bank is None:
            # seeded numpy, not cv2.randn (OpenCV's global RNG): lockstep runs must be reproducible
            rng = np.random.default_rng(self._seed + 2)
            sigma = float(self.spec.image_noise)
            bank = [
                np.rint(rng.standard_normal((height, width), dtype=np.float32) * sigma).astype(np.int16)
                for _ in range(NOISE_BANK)
            ]
            self._noise = {(width, height): bank}
        return bank[int(self.rng.integers(len(bank)))]

    # -- drawing -------------------------------------------------------------------------------------
    def _draw_tag(self, img: np.ndarray, K: np.ndarray, tag: CameraTag, corners_px: np.ndarray) -> None:
        h_img, w_img = img.shape
        x0 = max(0, int(np.floor(corners_px[:, 0].min())) - 1)
        y0 = max(0, int(np.floor(corners_px[:, 1].min())) - 1)
        x1 = min(w_img, int(np.ceil(corners_px[:, 0].max())) + 2)
        y1 = min(h_img, int(np.ceil(corners_px[:, 1].max())) + 2)
        if x1 <= x0 or y1 <= y0:
            return  # entirely outside the image
        # texels no smaller than pixels along the most foreshortened side: bilinear sampling then
        # draws every edge as a >= 1 px ramp (a camera pixel integrates; a point-sampled edge narrower
        # than a pixel would alias by up to 1/4 px)
        side_px = float(np.linalg.norm(corners_px - np.roll(corners_px, -1, axis=0), axis=1).min())
        cell = int(np.clip(np.floor(side_px / PRINTED_CELLS), 2, MAX_CELL_PX))
        if tag.faces_camera():
            tex = self.texture(tag.tag_id, cell)
        else:
            tex = np.full((PRINTED_CELLS * cell,) * 2, BACK_GREY, np.uint8)
        n = tex.shape[0]
        s = tag.size_m * PRINTED_CELLS / TAG_CELLS
        A = np.array([[n / s, 0.0, n / 2 - 0.5], [0.0, -n / s, n / 2 - 0.5], [0.0, 0.0, 1.0]])
        H_plane = K @ np.column_stack((tag.rotation[:, 0], tag.rotation[:, 1], tag.position))
        T = np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]])
        H = T @ H_plane @ np.linalg.inv(A)
        roi = img[y0:y1, x0:x1]
        cv2.warpPerspective(
            tex, H, (x1 - x0, y1 - y0), dst=roi, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_TRANSPARENT
        )

    def lens(self, camera) -> LensWarp:
        """The (cached) distortion warp of a distorted camera."""
        if self._lens is None or self._lens.camera != camera:
            self._lens = LensWarp(camera)
        return self._lens

    def render_clean(self, view: WorldView) -> np.ndarray:
        """Background + tags in depth order, through the lens (if distorted), no sensor effects."""
        if view.intrinsics.distorted:  # render the ideal image on a larger canvas, then distort it
            warp = self.lens(view.intrinsics)
            return warp.apply(self._paint(view, warp.canvas))
        return self._paint(view, view.intrinsics)

    def _paint(self, view: WorldView, intr) -> np.ndarray:
        """Background + tags in depth order for the pinhole camera ``intr``."""
        img = self.background(intr.width, intr.height).copy()
        K = intr.matrix
        for tag in sorted(view.tags, key=lambda t: -t.depth):  # far to near
            if np.any(tag.printed[:, 2] <= NEAR_M):  # crosses the near plane: not drawn
                continue
            self._draw_tag(img, K, tag, intr.project_unchecked(tag.printed))
        return img

    def render(self, view: WorldView) -> np.ndarray:
        """The camera image: clean render, then blur, exposure and noise (PerceptionSpec)."""
        img = self.render_clean(view)
        spec = self.spec
        if spec.blur_px > 0:  # optics first: the lens blurs radiance, the sensor saturates after
            img = cv2.GaussianBlur(img, (0, 0), float(spec.blur_px))
        if spec.exposure != 1.0:
            img = cv2.convertScaleAbs(img, alpha=float(spec.exposure))
        if spec.image_noise > 0:
            noisy = cv2.add(img, self._noise_field(img.shape[1], img.shape[0]), dtype=cv2.CV_16S)
            img = cv2.convertScaleAbs(noisy)  # saturates to 0..255
        return img


def world_renderer(spec: PerceptionSpec | None = None):
    """``render(world map) -> clean grey image``: the camera emulator for tools that only hold recorded
    robot/world messages (``sightline report``); raises DecodeError on a malformed message."""
    from perception_edge.world import parse_world

    renderer = TagRenderer(spec)
    return lambda world: renderer.render_clean(parse_world(world))
