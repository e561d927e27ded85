"""``sightline report FILE [-o DIR]``: everything about a run, from its bag alone.

Writes into DIR (default: ``<FILE stem>-report`` beside the bag):

- ``summary.json``: the ``sightline run`` summary (same fields, same code: :mod:`.summary`);
- ``distances.png``: Fig. 6 style, the exact distance d(T, O_j) of every occluder over time from the
  ground truth (>= 500 Hz) with the d_min line;
- ``features.png``: the target's four corners in the image over time (as perceived), the desired
  corners and the occluders at the start and the end;
- ``timing.md``: Table I columns (mean, min, max, std [ms]) for the MPC and the CBF-QP;
- ``camera.mp4``: the camera view with the Fig. 5 overlay (:mod:`.overlay`), one frame per feature frame:
  the edge's recorded frames when the bag has ``perception/image``, else re-rendered from robot/world.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.errors import DecodeError
from common.recording.bag import BagReader
from common.recording.summary import bag_scenario, summary_from_bag
from common.wire.features import attachment_fields, decode_frame


@dataclass(frozen=True)
class TruthSeries:
    stamp_ns: np.ndarray  # (K,) sender stamps [ns]
    t: np.ndarray  # (K,) sim time [s]
    distances: dict  # {occluder id: (K,) px}
    tags: list  # K x {id: (4,2) px}
    in_front: list  # K x {id: bool} all corners in front of the camera


def truth_series(reader: BagReader) -> TruthSeries:
    stamps, ts, tags, front = [], [], [], []
    dist: dict[int, list[float]] = {}
    rows = reader.decoded("/robot/truth")
    for _m, msg in rows:
        stamps.append(int(msg.get("stamp_ns", 0)))
        ts.append(float(msg.get("t", math.nan)))
        tags.append(
            {int(k): np.asarray(v, dtype=float).reshape(4, 2) for k, v in (msg.get("tags") or {}).items()}
        )
        front.append(
            {
                int(k): bool(np.all(np.asarray(v, dtype=float) > 0))
                for k, v in (msg.get("depth") or {}).items()
            }
        )
        for k, d in (msg.get("distances") or {}).items():
            dist.setdefault(int(k), [math.nan] * (len(ts) - 1)).append(math.nan if d is None else float(d))
        for lst in dist.values():
            if len(lst) < len(ts):
                lst.append(math.nan)
    return TruthSeries(
        np.asarray(stamps, dtype=np.int64),
        np.asarray(ts),
        {k: np.asarray(v) for k, v in dist.items()},
        tags,
        front,
    )


def feature_frames(reader: BagReader) -> list[tuple[int, dict]]:
    """(capture_ns, {id: (4,2) corners px}) per recorded feature frame (undecodable frames skipped)."""
    key = reader.key_for("/perception/features")
    out = []
    if key is None:
        return out
    for m in reader.messages([key]):
        try:
            recs = decode_frame(m.payload)
        except DecodeError:
            continue
        fields = attachment_fields(m.attachment) if m.attachment else None
        cap = m.publish_time_ns if fields is None else fields[1]
        out.append((cap, {r.tag_id: r.corners_array for r in recs}))
    return out


def recorded_images(reader: BagReader) -> dict[int, bytes]:
    """{capture stamp_ns: JPEG} of the edge's perception/image messages (empty when not recorded)."""
    if reader.key_for("/perception/image") is None:
        return {}
    out = {}
    for _m, msg in reader.decoded("/perception/image"):
        data, stamp = msg.get("data"), msg.get("stamp_ns")
        if isinstance(data, bytes) and isinstance(stamp, int):
            out[stamp] = data
    return out


def _recorded_image(jpeg: bytes | None, size: tuple[int, int]):
    """A recorded JPEG as a BGR image of ``size``, or None (missing or undecodable)."""
    import cv2

    if jpeg is None:
        return None
    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        return None
    return cv2.resize(img, size, interpolation=cv2.INTER_AREA)


def world_messages(bag: str | Path) -> dict[int, dict]:
    """{stamp_ns: robot/world message} of a bag (what the camera emulator renders a frame from)."""
    with BagReader(bag) as reader:
        return {int(msg.get("stamp_ns", -1)): msg for _m, msg in reader.decoded("/robot/world")}


def plot_distances(truth: TruthSeries, d_min: float, title: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.6), dpi=110)
    for k in sorted(truth.distances):
        d = truth.distances[k]
        ok = np.isfinite(d)
        label = f"object {k}" + (f" (min {np.nanmin(d):.1f} px)" if ok.any() else "")
        ax.plot(truth.t, d, lw=1.4, label=label)
    ax.axhline(d_min, color="k", ls="--", lw=1.0, label=f"$d_{{min}}$ = {d_min:g} px")
    ax.set_xlabel("t [s]")
    ax.set_ylabel(r"$d(\mathbb{T}, \mathbb{O}_j)$ [px]")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_features(frames, truth: TruthSeries, scenario, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cam = scenario.camera
    fig, ax = plt.subplots(figsize=(7, 7 * cam.height / cam.width + 0.6), dpi=110)
    target = scenario.target.id
    traj = np.array([f[target] if target in f else np.full((4, 2), np.nan) for _, f in frames]).reshape(
        -1, 4, 2
    )
    for i in range(4):
        if traj.size:
            ax.plot(traj[:, i, 0], traj[:, i, 1], lw=1.2, label=f"corner {i}")
            first = np.flatnonzero(np.isfinite(traj[:, i, 0]))
            if first.size:
                ax.plot(*traj[first[0], i], "o", ms=4, color="k")
    des = np.asarray(scenario.control.desired_px, dtype=float)
    ax.plot(des[:, 0], des[:, 1], "x", ms=9, mew=2, color="tab:blue", label="desired")
    for idx, style in ((0, ":"), (-1, "-")):
        if truth.tags:
            for k, c in truth.tags[idx].items():
                if k != target and truth.in_front[idx].get(k, True):
                    poly = np.vstack([c, c[:1]])
                    ax.plot(poly[:, 0], poly[:, 1], style, color="tab:orange", lw=1.0)
    ax.set_xlim(0, cam.width)
    ax.set_ylim(cam.height, 0)
    ax.set_aspect("equal")
    ax.set_xlabel("u [px]")
    ax.set_ylabel("v [px]")
    ax.set_title("target corners in the image (occluders: dotted at start, solid at end)", fontsize=9)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def timing_table(summary: dict) -> str:
    """Table I columns: computation time [ms] mean, min, max, std for the MPC and the CBF-QP."""

    def f(x):
        return "-" if x is None else f"{x:.3f}"

    lines = [
        f"# Computation times: {summary['scenario']} / {summary['controller']}",
        "",
        "| Controller | Mean [ms] | Min [ms] | Max [ms] | Std [ms] | n |",
        "|---|---|---|---|---|---|",
    ]
    for name, key in (("MPC", "mpc"), ("CBF-QP", "cbf")):
        s = summary["timing_ms"][key]
        lines.append(
            f"| {name} | {f(s['mean'])} | {f(s['min'])} | {f(s['max'])} | {f(s['std'])} | {s.get('n', 0)} |"
        )
    return "\n".join(lines) + "\n"


def _camera_image(render_world, world: dict | None, size: tuple[int, int]):
    """The emulated camera image of a recorded robot/world message (BGR, ``size``), or None."""
    import cv2

    if render_world is None or world is None:
        return None
    try:
        grey = render_world(world)
    except Exception:  # a malformed world message: fall back to the plain canvas for this frame
        return None
    return cv2.cvtColor(cv2.resize(grey, size, interpolation=cv2.INTER_AREA), cv2.COLOR_GRAY2BGR)


def write_video(
    frames,
    truth: TruthSeries,
    scenario,
    path: Path,
    scale: float = 0.5,
    progress: bool = False,
    worlds: dict | None = None,
    images: dict | None = None,
    render_world=None,
) -> int:
    """MP4 (mp4v) camera view with the Fig. 5 overlay; returns the number of frames written.

    ``images``: {stamp_ns: JPEG} recorded by the edge (perception/image): the frame the camera saw.
    Else ``worlds``: {stamp_ns: robot/world message}; a frame whose world is known is drawn by
    ``render_world(world) -> grey image`` (the CLI passes the edge's camera emulator,
    :func:`perception_edge.render.world_renderer`), else on a plain canvas from the truth polygons.
    Without ground truth (a real robot's bag) the occlusion zones are drawn around the detected occluders."""
    import cv2
    from tqdm import tqdm

    from common.recording.overlay import blank_canvas, draw_overlay, draw_tags

    cam = scenario.camera
    size = (int(round(cam.width * scale)), int(round(cam.height * scale)))
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), float(cam.rate_hz), size)
    if not writer.isOpened():
        raise OSError(f"cannot open an mp4v video writer for {path}")
    d_min = scenario.control.d_min_px
    desired = np.asarray(scenario.control.desired_px, dtype=float)
    n = 0
    try:
        for cap, detected in tqdm(frames, desc="video", unit="frame", disable=not progress, leave=False):
            img = _recorded_image((images or {}).get(cap), size)
            if img is None:
                img = _camera_image(render_world, (worlds or {}).get(cap), size)
            rendered = img is not None
            img = img if rendered else blank_canvas(*size)
            k = (
                int(np.clip(np.searchsorted(truth.stamp_ns, cap), 0, len(truth.stamp_ns) - 1))
                if truth.tags
                else -1
            )
            tags = truth.tags[k] if k >= 0 else {}
            front = truth.in_front[k] if k >= 0 else {}
            visible = {i: c for i, c in tags.items() if front.get(i, True)}
            if not truth.tags:  # no ground truth (a real camera): the zones of what was detected
                visible = dict(detected)
            if not rendered:
                draw_tags(img, visible, scale)
            dmin = min(
                (float(v[k]) for v in truth.distances.values() if k >= 0 and np.isfinite(v[k])),
                default=math.nan,
            )
            t = truth.t[k] if k >= 0 else cap * 1e-9
            draw_overlay(
                img,
                visible,
                detected,
                d_min,
                desired,
                scale,
                scenario.target.id,
                f"t = {t:5.2f} s   min d = {dmin:6.1f} px   d_min = {d_min:g} px",
            )
            writer.write(img)
            n += 1
    finally:
        writer.release()
    return n


def make_report(
    bag: str | Path,
    out_dir: str | Path | None = None,
    scenario_override: str | None = None,
    video: bool = True,
    video_scale: float = 0.5,
    progress: bool = False,
    plain_canvas: bool = False,
    render_world=None,
) -> dict:
    """Write the report files; returns {name: path} plus the summary under ``summary_data``.

    Video frames: the recorded camera frames when the bag has them; else ``render_world(world) ->
    grey image`` of each robot/world message (None: a plain canvas); ``plain_canvas`` forces the canvas."""
    bag = Path(bag)
    out = Path(out_dir) if out_dir else bag.with_name(bag.stem + "-report")
    out.mkdir(parents=True, exist_ok=True)
    with BagReader(bag) as reader:
        scenario = bag_scenario(reader, scenario_override)
        summary = summary_from_bag(reader, scenario, progress)
        truth = truth_series(reader)
        frames = feature_frames(reader)
        images = {} if plain_canvas else recorded_images(reader)
    files = {
        "summary": out / "summary.json",
        "distances": out / "distances.png",
        "features": out / "features.png",
        "timing": out / "timing.md",
    }
    files["summary"].write_text(json.dumps(summary, indent=1, default=str))
    plot_distances(
        truth,
        scenario.control.d_min_px,
        f"{summary['scenario']} / {summary['controller']}",
        files["distances"],
    )
    plot_features(frames, truth, scenario, files["features"])
    files["timing"].write_text(timing_table(summary))
    if video and frames:
        files["video"] = out / "camera.mp4"
        worlds = None if plain_canvas or images or render_world is None else world_messages(bag)
        write_video(
            frames,
            truth,
            scenario,
            files["video"],
            video_scale,
            progress,
            worlds,
            images or None,
            render_world,
        )
        files["video_source"] = (
            "recorded images" if images else "camera emulator" if worlds else "plain canvas"
        )
    return {**{k: str(v) for k, v in files.items()}, "summary_data": summary}
