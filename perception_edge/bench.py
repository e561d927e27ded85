"""``sightline bench perception [--json]``: detect + PnP times and corner error on the rig's frames
(per resolution) and on the realistic corpus.

The four-tag scene (perception_edge/scene.py: target + three occluders, 0.6-1.1 m, tilted, moving a
little every frame so that the tracked detector really tracks) is rendered at 1280x720 (D435i colour
intrinsics) and 640x480, on one OpenCV thread. Corner error = distance of each detected corner to the
K-projection of the true corner [px]. Same-process references: the detector's ``full`` strategy and
OpenCV ArUco with CORNER_REFINE_SUBPIX on the same frames.

``realistic`` (``--realistic-images N``, 0 skips it): the seeded corpus of perception_edge/corpus.py
(tags of 12-60 px, tilt to 70 deg, blur, gradients, vignetting, noise, JPEG 50-90), every image
searched whole by TagDetector (strategy ``full``, the search of a first or lost frame) and by the
reference AprilTag 3 library (pupil-apriltags, same settings as ours, its own corners) in the same run:
recall (found / true tags, ``by_size`` per side bin), corner error median / p99 [px] over the corners
of the found tags, time per frame (detect + PnP for ours, detect for the reference) [ms].

``--distortion K1[,...]``: the camera gets that lens (OpenCV model): the renderer warps through it and the
detection time includes the edge's undistortion + distortion-aware PnP; corner errors are in ideal pixels.

Output (``--json``): {"1280x720": {"render_ms": {"median", "p99"}, "detect_pnp_ms": {"median", "p99"},
"corner_error_px": {"median", "max"}, ...extra}, "640x480": {...}, "realistic": {"ours": {"recall",
"corner_error_px": {"median", "p99"}, "time_ms": {"median", "p99"}, "false_positives", "by_size"},
"reference_apriltag3": {same}, "recall_ratio", "images", "tags"}}.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import time

import cv2
import numpy as np

from common.camera import CameraIntrinsics
from common.machine import cpu_model
from common.scenario import PerceptionSpec
from perception_edge.apriltag import AprilTag3
from perception_edge.corpus import CorpusGenerator, CorpusSpec, score
from perception_edge.detect import TagDetector
from perception_edge.render import TagRenderer
from perception_edge.scene import four_tag_scene
from perception_edge.synthetic import tag_visibility
from perception_edge.undistort import undistort_detections
from perception_edge.world import parse_world

SIZES = {0: 0.1, 1: 0.1, 2: 0.1, 3: 0.1}  # black-square sides of the scene's tags [m]
RESOLUTIONS = {
    "1280x720": CameraIntrinsics(),  # RealSense D435i colour
    "640x480": CameraIntrinsics(fx=615.0, fy=615.0, cx=319.5, cy=239.5, width=640, height=480),
}


def _stats(x) -> dict:
    a = np.asarray(x, dtype=float)
    return (
        {"median": float(np.median(a)), "p99": float(np.percentile(a, 99))}
        if a.size
        else {"median": None, "p99": None}
    )


def _err_stats(x) -> dict:
    a = np.asarray(x, dtype=float)
    return {"median": float(np.median(a)), "max": float(a.max()), "mean": float(a.mean())} if a.size else {}


def _corner_errors(dets, truth: dict) -> list[float]:
    """Distance of each detected corner of a tag in ``truth`` to its true corner [px]."""
    return [e for d in dets if d.tag_id in truth for e in np.linalg.norm(d.corners - truth[d.tag_id], axis=1)]


class _Timer:
    """Wall and thread-CPU times of one measured step [ms] (CPU: what one core spends, without the waits
    of a shared machine)."""

    def __init__(self):
        self.wall_ms: list[float] = []
        self.cpu_ms: list[float] = []

    @contextlib.contextmanager
    def measure(self):
        c0, t0 = time.thread_time(), time.perf_counter()
        yield
        self.wall_ms.append((time.perf_counter() - t0) * 1e3)
        self.cpu_ms.append((time.thread_time() - c0) * 1e3)


class _References:
    """The same-process references on the same frames: the detector's ``full`` strategy (+ the edge's
    undistortion) and OpenCV ArUco with CORNER_REFINE_SUBPIX."""

    def __init__(self):
        self.full = TagDetector(SIZES, strategy="full")
        p = cv2.aruco.DetectorParameters()
        p.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
        self.subpix = cv2.aruco.ArucoDetector(dictionary, p)
        self.full_time, self.subpix_time = _Timer(), _Timer()
        self.full_err: list[float] = []
        self.subpix_err: list[float] = []

    def measure(self, img: np.ndarray, intr: CameraIntrinsics, truth: dict) -> None:
        with self.full_time.measure():
            fd = undistort_detections(self.full.detect(img, intr), intr, SIZES, 0.1)
        self.full_err += _corner_errors(fd, truth)
        with self.subpix_time.measure():
            corners, ids, _ = self.subpix.detectMarkers(img)
        for c, i in zip(corners, [] if ids is None else ids.ravel(), strict=False):
            if int(i) in truth:
                ideal = intr.undistort_pixels(c.reshape(4, 2))
                self.subpix_err += list(np.linalg.norm(ideal - truth[int(i)], axis=1))

    def report(self) -> dict:
        return {
            "reference_full_strategy": {
                "detect_pnp_ms": _stats(self.full_time.wall_ms),
                "detect_pnp_cpu_ms": _stats(self.full_time.cpu_ms),
                "corner_error_px": _err_stats(self.full_err),
            },
            "reference_aruco_subpix": {
                "detect_ms": _stats(self.subpix_time.wall_ms),
                "detect_cpu_ms": _stats(self.subpix_time.cpu_ms),
                "corner_error_px": _err_stats(self.subpix_err),
            },
        }


def bench_resolution(intr: CameraIntrinsics, frames: int, spec: PerceptionSpec) -> dict:
    """Render + tracked detect/PnP of the moving four-tag scene at ``intr``, references every 4th frame."""
    renderer = TagRenderer(spec, seed=1)
    tracked = TagDetector(SIZES, strategy="tracked")
    refs = _References()
    render, detect = _Timer(), _Timer()
    err: list[float] = []
    expected = found = 0
    for k in range(frames):
        view = parse_world(four_tag_scene(intr, stamp_ns=k * 33_333_333, phase=2 * np.pi * k / 90))
        truth = {v.tag.tag_id: v.corners_px for v in tag_visibility(view) if v.visible(0.0)}
        with render.measure():
            img = renderer.render(view)
        with detect.measure():
            dets = tracked.detect(img, intr)
            if intr.distorted:  # the edge's undistortion + distortion-aware PnP is part of its per-frame cost
                dets = undistort_detections(dets, intr, SIZES, 0.1)
        expected += len(truth)
        found += sum(d.tag_id in truth for d in dets)
        err += _corner_errors(dets, truth)
        if k % 4 == 0:  # references on every 4th frame (keeps the run short)
            refs.measure(img, intr, truth)
    return {
        "render_ms": _stats(render.wall_ms),
        "detect_pnp_ms": _stats(detect.wall_ms),
        "corner_error_px": _err_stats(err),
        "render_cpu_ms": _stats(render.cpu_ms),
        "detect_pnp_cpu_ms": _stats(detect.cpu_ms),
        "frames": frames,
        "tags_expected": expected,
        "detected_fraction": found / max(1, expected),
        "detector": "OpenCV ArUco tag36h11, 1/2+1/4-res pyramid + tracked ROIs + full search every "
        f"{tracked.full_every} frames, edge-fit corners, IPPE_SQUARE",
        "full_searches": tracked.stats.full_searches,
        **refs.report(),
        "machine": {
            "nproc": os.cpu_count(),
            "cpu": cpu_model(),
            "opencv": cv2.__version__,
            "cv2_threads": cv2.getNumThreads(),
        },
    }


SIZE_BINS = (12.0, 20.0, 30.0, 45.0, 61.0)  # side_px bins of the realistic section [px]


def _summary(scores, times_ms, sides) -> dict:
    errors = [e for s in scores for e in s.corner_errors]
    found_sides = np.array([x for s in scores for x in s.found_sides])
    by_size = {}
    for lo, hi in zip(SIZE_BINS[:-1], SIZE_BINS[1:], strict=True):
        n = int(((sides >= lo) & (sides < hi)).sum())
        k = int(((found_sides >= lo) & (found_sides < hi)).sum())
        by_size[f"{lo:.0f}-{hi:.0f}px"] = {"tags": n, "recall": k / n if n else None}
    return {
        "recall": sum(s.found for s in scores) / max(1, sum(s.tags for s in scores)),
        "corner_error_px": _stats(errors),
        "time_ms": _stats(times_ms),
        "false_positives": sum(s.false_positives for s in scores),
        "by_size": by_size,
    }


def bench_realistic(images: int, seed: int = CorpusSpec.seed) -> dict:
    """Recall, corner error and time of TagDetector and of AprilTag 3 on the same corpus images."""
    corpus = CorpusGenerator(CorpusSpec(images=images, seed=seed)).generate()
    ours = TagDetector(None, strategy="full")
    reference = AprilTag3()
    results = {"ours": ([], []), "reference": ([], [])}
    for item in corpus:
        t0 = time.perf_counter()
        dets = ours.detect(item.image, item.intrinsics)
        t1 = time.perf_counter()
        ref = reference.detect_quads(item.image)
        t2 = time.perf_counter()
        results["ours"][0].append(score(item, [(d.tag_id, d.corners) for d in dets]))
        results["ours"][1].append((t1 - t0) * 1e3)
        results["reference"][0].append(score(item, ref))
        results["reference"][1].append((t2 - t1) * 1e3)
    sides = np.array([t.side_px for item in corpus for t in item.tags])
    out = {k: _summary(sc, ms, sides) for k, (sc, ms) in results.items()}
    spec = CorpusSpec(images=images, seed=seed)
    return {
        "images": images,
        "tags": int(sides.size),
        "seed": seed,
        "corpus": {
            "size": f"{spec.width}x{spec.height}",
            "side_px": list(spec.side_px),
            "max_tilt_deg": spec.max_tilt_deg,
            "jpeg_quality": list(spec.jpeg_quality),
            "blur_px": list(spec.blur_px),
        },
        "ours": out["ours"],
        "reference_apriltag3": out["reference"],
        "recall_ratio": out["ours"]["recall"] / max(1e-12, out["reference"]["recall"]),
        "detector": "TagDetector strategy full: AprilTag 3 whole-image search + edge-fit corners "
        "(or the library's, whichever fits the IPPE pose better), IPPE_SQUARE",
        "reference": "pupil-apriltags (AprilTag 3) tag36h11, quad_decimate 1, refine_edges, 1 thread",
    }


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print JSON only")
    parser.add_argument("--frames", type=int, default=200, help="frames per resolution")
    parser.add_argument("--threads", type=int, default=1, help="OpenCV threads (the goal is one core)")
    parser.add_argument("--resolution", action="append", choices=sorted(RESOLUTIONS), help="default: both")
    parser.add_argument(
        "--realistic-images",
        type=int,
        default=48,
        help="images of the realistic corpus (0: skip that section)",
    )
    parser.add_argument(
        "--distortion",
        default=None,
        metavar="K1[,K2,P1,P2,K3]",
        help="lens distortion (OpenCV model): rendered through it; undistortion + PnP timed with detection",
    )


def run(args: argparse.Namespace) -> int:
    cv2.setNumThreads(int(args.threads))
    spec = PerceptionSpec()  # image noise 2 grey levels, no blur, exposure 1
    dist = ()
    if args.distortion:
        dist = tuple(float(x) for x in args.distortion.split(","))
        dist = dist + (0.0,) * (5 - len(dist)) if len(dist) < 5 else dist
    out = {
        name: bench_resolution(dataclasses.replace(RESOLUTIONS[name], distortion=dist), args.frames, spec)
        for name in (args.resolution or RESOLUTIONS)
    }
    for r in out.values():
        r["distortion"] = list(dist)
    if args.realistic_images > 0:
        out["realistic"] = bench_realistic(args.realistic_images)
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        for name, r in out.items():
            if name == "realistic":
                o, ref = r["ours"], r["reference_apriltag3"]
                print(
                    f"realistic ({r['images']} images, {r['tags']} tags): recall {o['recall']:.3f} "
                    f"(reference {ref['recall']:.3f}, ratio {r['recall_ratio']:.3f}), corner error median "
                    f"{o['corner_error_px']['median']:.3f} p99 {o['corner_error_px']['p99']:.3f} px "
                    f"(reference {ref['corner_error_px']['median']:.3f} / {ref['corner_error_px']['p99']:.3f}), "
                    f"{o['time_ms']['median']:.1f} ms/frame (reference {ref['time_ms']['median']:.1f})"
                )
                continue
            print(
                f"{name}: render {r['render_ms']['median']:.2f} ms (p99 {r['render_ms']['p99']:.2f}), "
                f"detect+PnP {r['detect_pnp_ms']['median']:.2f} ms (p99 {r['detect_pnp_ms']['p99']:.2f}; "
                f"CPU {r['detect_pnp_cpu_ms']['median']:.2f} ms), "
                f"corner error median {r['corner_error_px']['median']:.3f} px max {r['corner_error_px']['max']:.3f}, "
                f"detected {100 * r['detected_fraction']:.1f} %; reference ArUco SUBPIX "
                f"{r['reference_aruco_subpix']['detect_ms']['median']:.2f} ms (CPU "
                f"{r['reference_aruco_subpix']['detect_cpu_ms']['median']:.2f}), "
                f"{r['reference_aruco_subpix']['corner_error_px'].get('median', float('nan')):.3f} px"
            )
    return 0
