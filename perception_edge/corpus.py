"""A realistic tag36h11 test corpus, generated: the emulator's renderer plus what real cameras do.

Each image (default 800x600) holds up to 12 tags on a 4x3 grid of cells, each tag's whole printed
extent inside its cell, so every tag is fully visible and none overlaps another (a tag that does not
fit, or falls outside the size or tilt range, is drawn again). Per tag: black-square size 12-60 px (sqrt of its image area, about log-uniform), tilt 0-70
degrees between its normal and the viewing ray (drawn about a random in-plane axis) (the foreshortened side is then down to cos 70 = 0.34 of the other),
random roll, depth 0.4-3 m; ids drawn from 0..586 with a third of the tags id 0 (repeated ids, as in
photographs of many tags). Per image, in camera order:

  1. render (perception_edge/render.py, ``render_clean``) at ``SUPERSAMPLE`` x the resolution with
     K_hi = [[s fx, 0, s cx + (s-1)/2], [0, s fy, s cy + (s-1)/2], [0, 0, 1]]  (pixel centres at integers);
  2. tag contrast: paper and ink between black level 0-60 and white level 140-255;
  3. optics: defocus (disk PSF, radius 0.5-2 px) and/or linear motion blur (length 0.5-2 px, random
     direction), both centred so the 50 % edge crossing stays on the true edge;
  4. light: gain = (1 + a (u - u0)/W + b (v - v0)/H) (1 - k r^2), a, b in +-0.5 (gradient), k in 0-0.5
     (vignetting, r = distance from the centre / half diagonal);
  5. pixel integration: INTER_AREA down to the output size (the box filter of a pixel);
  6. sensor: shot noise (variance g * I, g in 0.05-0.5 grey levels) + read noise (std 1-4 grey levels);
  7. JPEG at quality 50-90 (cv2.imencode / imdecode).

Truth: the K-projection of each tag's black-square corners at the output intrinsics, TL TR BR BL (the
order and pixel-centre convention of common/tags.py and TagDetector) [px]. Everything is drawn from one
``np.random.default_rng(seed)``: the same spec gives the same images.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from common.camera import CameraIntrinsics
from common.scenario import PerceptionSpec
from perception_edge.render import TagRenderer
from perception_edge.scene import facing_rotation
from perception_edge.world import WorldView, camera_tag

SUPERSAMPLE = 3  # render at 3x, then integrate pixels with INTER_AREA
GRID = (4, 3)  # cells across, down
DEG = np.pi / 180.0


@dataclass(frozen=True)
class CorpusSpec:
    images: int = 24
    width: int = 800  # [px]
    height: int = 600  # [px]
    seed: int = 19
    side_px: tuple[float, float] = (12.0, 60.0)  # sqrt(image area) of the black square [px]
    max_tilt_deg: float = 70.0  # [deg]
    jpeg_quality: tuple[int, int] = (50, 90)
    blur_px: tuple[float, float] = (0.5, 2.0)  # defocus radius and motion length [px]
    read_noise: tuple[float, float] = (1.0, 4.0)  # [grey levels]
    fill: float = 0.85  # probability that a grid cell holds a tag
    repeated_id_fraction: float = 1.0 / 3.0  # tags that are id 0


@dataclass(frozen=True)
class CorpusTag:
    tag_id: int
    corners: np.ndarray  # (4,2) true black-square corners TL TR BR BL [px]
    side_px: float  # sqrt of the image area [px]
    tilt_deg: float  # angle between the tag normal and the viewing ray of its centre [deg]


@dataclass(frozen=True)
class CorpusImage:
    image: np.ndarray  # uint8 grey (H, W), JPEG-decoded
    intrinsics: CameraIntrinsics
    tags: tuple[CorpusTag, ...]
    conditions: dict  # what was applied (jpeg_quality, defocus_px, motion_px, read_noise, ...)


def _disk(radius_px: float) -> np.ndarray:
    """Normalised disk PSF of ``radius_px`` (supersampled pixels), anti-aliased at its rim."""
    r = int(np.ceil(radius_px)) + 1
    y, x = np.mgrid[-r : r + 1, -r : r + 1]
    k = np.clip(radius_px + 0.5 - np.hypot(x, y), 0.0, 1.0).astype(np.float32)
    return k / k.sum()


def _line(length_px: float, angle: float) -> np.ndarray:
    """Normalised centred line PSF of ``length_px`` (supersampled pixels) along ``angle`` [rad]."""
    r = int(np.ceil(length_px / 2)) + 1
    k = np.zeros((2 * r + 1, 2 * r + 1), np.float32)
    n = max(2, int(np.ceil(4 * length_px)))
    for t in np.linspace(-length_px / 2, length_px / 2, n):
        u, v = r + t * np.cos(angle), r + t * np.sin(angle)
        u0, v0 = int(np.floor(u)), int(np.floor(v))
        fu, fv = u - u0, v - v0
        k[v0, u0] += (1 - fu) * (1 - fv)
        k[v0, u0 + 1] += fu * (1 - fv)
        k[v0 + 1, u0] += (1 - fu) * fv
        k[v0 + 1, u0 + 1] += fu * fv
    return k / k.sum()


def _side_and_tilt(tag, intr: CameraIntrinsics) -> tuple[float, float]:
    """sqrt of the black square's image area [px] and the angle between the tag's normal and the
    viewing ray of its centre [deg]."""
    corners = intr.project_unchecked(tag.corners)
    x, y = corners[:, 0], corners[:, 1]
    area = 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))
    ray = tag.position / np.linalg.norm(tag.position)
    tilt = float(np.degrees(np.arccos(min(1.0, abs(float(tag.rotation[:, 2] @ ray))))))
    return float(np.sqrt(area)), tilt


class CorpusGenerator:
    """``generate()`` -> list of CorpusImage; ``image(k)`` one of them (independent of the others)."""

    def __init__(self, spec: CorpusSpec | None = None):
        self.spec = spec or CorpusSpec()
        self._renderer = TagRenderer(PerceptionSpec(image_noise=0.0), seed=self.spec.seed)

    def generate(self) -> list[CorpusImage]:
        return [self.image(k) for k in range(self.spec.images)]

    def _place(self, rng: np.random.Generator, intr: CameraIntrinsics):
        """Tags (CameraTag at the output intrinsics) on the grid, with their side and tilt."""
        sp = self.spec
        cw, ch = sp.width / GRID[0], sp.height / GRID[1]
        out = []
        for gy in range(GRID[1]):
            for gx in range(GRID[0]):
                if rng.random() > sp.fill:
                    continue
                cell = np.array([[gx * cw, gy * ch], [(gx + 1) * cw, (gy + 1) * ch]])
                for _attempt in range(20):  # a steep tag may not fit its cell: draw it again
                    tag = self._draw_tag(rng, intr, cell)
                    printed = intr.project_unchecked(tag.printed)
                    side, tilt = _side_and_tilt(tag, intr)
                    if (
                        np.all(printed >= cell[0] + 2)  # the whole printed tag in its cell: visible,
                        and np.all(printed <= cell[1] - 2)  # and overlapping no other tag
                        and sp.side_px[0] <= side <= sp.side_px[1]
                        and tilt <= sp.max_tilt_deg
                    ):
                        out.append(tag)
                        break
        return out

    def _draw_tag(self, rng: np.random.Generator, intr: CameraIntrinsics, cell: np.ndarray):
        sp = self.spec
        side = float(np.exp(rng.uniform(*np.log(sp.side_px))))
        tilt = float(rng.uniform(0.0, sp.max_tilt_deg)) * DEG
        axis = rng.uniform(0, 2 * np.pi)
        roll = rng.uniform(-np.pi, np.pi)
        z = float(rng.uniform(0.4, 3.0))
        size_m = side * z / (intr.fx * np.sqrt(np.cos(tilt)))  # the image area shrinks by cos(tilt)
        c = cell[0] + rng.uniform(0.2, 0.8, 2) * (cell[1] - cell[0])
        p = np.array([(c[0] - intr.cx) * z / intr.fx, (c[1] - intr.cy) * z / intr.fy, z])
        R = facing_rotation(tilt * np.cos(axis), tilt * np.sin(axis), roll)
        tag_id = 0 if rng.random() < sp.repeated_id_fraction else int(rng.integers(1, 587))
        return camera_tag(tag_id, size_m, R, p, np.eye(3), np.zeros(3))

    def image(self, k: int) -> CorpusImage:
        sp = self.spec
        rng = np.random.default_rng([sp.seed, k])
        f = float(rng.uniform(500, 1000))
        intr = CameraIntrinsics(f, f, (sp.width - 1) / 2, (sp.height - 1) / 2, sp.width, sp.height)
        tags = self._place(rng, intr)
        s = SUPERSAMPLE
        hi = CameraIntrinsics(
            s * f, s * f, s * intr.cx + (s - 1) / 2, s * intr.cy + (s - 1) / 2, s * sp.width, s * sp.height
        )
        view = WorldView(k, 0, hi, tuple(tags))
        img = self._renderer.render_clean(view).astype(np.float32)
        cond = {
            "black": float(rng.uniform(0, 60)),
            "white": float(rng.uniform(140, 255)),
            "defocus_px": float(rng.uniform(*sp.blur_px)) if rng.random() < 0.7 else 0.0,
            "motion_px": float(rng.uniform(*sp.blur_px)) if rng.random() < 0.5 else 0.0,
            "gradient": rng.uniform(-0.5, 0.5, 2).tolist(),
            "vignetting": float(rng.uniform(0.0, 0.5)),
            "shot_gain": float(rng.uniform(0.05, 0.5)),
            "read_noise": float(rng.uniform(*sp.read_noise)),
            "jpeg_quality": int(rng.integers(sp.jpeg_quality[0], sp.jpeg_quality[1] + 1)),
        }
        img = cond["black"] + img * ((cond["white"] - cond["black"]) / 255.0)
        if cond["defocus_px"] > 0:
            img = cv2.filter2D(img, -1, _disk(s * cond["defocus_px"]), borderType=cv2.BORDER_REFLECT)
        if cond["motion_px"] > 0:
            psf = _line(s * cond["motion_px"], float(rng.uniform(0, np.pi)))
            img = cv2.filter2D(img, -1, psf, borderType=cv2.BORDER_REFLECT)
        img = cv2.resize(img, (sp.width, sp.height), interpolation=cv2.INTER_AREA)
        v, u = np.mgrid[0 : sp.height, 0 : sp.width].astype(np.float32)
        a, b = cond["gradient"]
        r2 = ((u - intr.cx) ** 2 + (v - intr.cy) ** 2) / ((sp.width / 2) ** 2 + (sp.height / 2) ** 2)
        img *= (1 + a * (u / sp.width - 0.5) + b * (v / sp.height - 0.5)) * (1 - cond["vignetting"] * r2)
        sigma = np.sqrt(cond["shot_gain"] * np.maximum(img, 0) + cond["read_noise"] ** 2)
        img += rng.standard_normal(img.shape, dtype=np.float32) * sigma
        img = np.clip(np.rint(img), 0, 255).astype(np.uint8)
        ok, jpg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, cond["jpeg_quality"]])
        if not ok:
            raise RuntimeError("JPEG encoding failed")
        img = cv2.imdecode(jpg, cv2.IMREAD_GRAYSCALE)
        truth = [
            CorpusTag(t.tag_id, intr.project_unchecked(t.corners), *_side_and_tilt(t, intr)) for t in tags
        ]
        return CorpusImage(img, intr, tuple(truth), cond)


@dataclass(frozen=True)
class Score:
    """One detector on one corpus image."""

    tags: int  # true tags in the image
    found: int  # true tags matched by a detection of the same id
    false_positives: int  # detections matching no true tag
    corner_errors: tuple[float, ...]  # |detected - true| of every corner of every found tag [px]
    found_sides: tuple[float, ...]  # side_px of the found tags [px]


def score(image: CorpusImage, detections) -> Score:
    """Match ``detections`` ((tag_id, quad (4,2) TL TR BR BL [px]) pairs) to the true tags: same id,
    centre within half the tag's side (several tags may share an id), each used once."""
    dets = [(int(i), np.asarray(q, dtype=float).reshape(4, 2)) for i, q in detections]
    used: set[int] = set()
    errors: list[float] = []
    sides: list[float] = []
    for t in image.tags:
        centre = t.corners.mean(axis=0)
        best = None
        for k, (i, q) in enumerate(dets):
            if i != t.tag_id or k in used:
                continue
            d = float(np.linalg.norm(q.mean(axis=0) - centre))
            if d < 0.5 * t.side_px and (best is None or d < best[0]):
                best = (d, k)
        if best is not None:
            used.add(best[1])
            errors += np.linalg.norm(dets[best[1]][1] - t.corners, axis=1).tolist()
            sides.append(t.side_px)
    return Score(len(image.tags), len(used), len(dets) - len(used), tuple(errors), tuple(sides))
