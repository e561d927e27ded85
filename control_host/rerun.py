"""``sightline rerun FILE``: feed a recording's feature frames through a fresh control core, offline.

Deterministic: frames go to a new :class:`ControlCore` (EKF, object map, MPC synchronous, CBF-QP) in
recorded order with the recorded timing (each frame's ``now`` is the ``stamp_ns`` of the recorded
control/diag that answered it, i.e. exactly what the live core was given; without diag: the capture time
in lockstep, the receive time in realtime) and the camera pose the live service gave it (from the
recorded robot/state messages stamped up to the frame's capture, the rule of control_host/camera_pose.py). Frames the live service never handed to its core (realtime:
superseded by a newer one) are skipped the same way. The new commands are compared with the recorded
control/cmd of the same frame (``frame_stamp_ns``): max and RMS difference per twist component and the
overall ``max_abs_diff`` [m/s, rad/s].

Re-running a lockstep bag with its own controller reproduces its commands within solver tolerance (the
regression test); a realtime bag's MPC ran in its own thread, so its commands depend on wall-clock
solve times and differ. ``--set control.cbf.gamma=2`` changes a scenario parameter before the rerun.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from common.errors import InvalidArgumentError
from common.modes import Clock, Controller
from common.recording.bag import BagReader
from common.recording.summary import bag_scenario, clock_of, recorded_controller

COMPONENTS = ("vx", "vy", "vz", "wx", "wy", "wz")
_INDEX = re.compile(r"^(\w+)\[(\d+)\]$")


def apply_sets(scenario, assignments: Sequence[str]):
    """A copy of ``scenario`` with dotted-path assignments applied (``control.mpc.horizon=5``,
    ``occluders[0].size_m=0.12``; values are JSON, else strings). Raises InvalidArgumentError/ScenarioError."""
    from common.scenario import scenario_from_dict

    if not assignments:
        return scenario
    data = dataclasses.asdict(scenario)
    data.pop("source", None)
    data = json.loads(json.dumps(data))  # tuples -> lists, as parsed from TOML
    for a in assignments:
        path, sep, raw = a.partition("=")
        if not sep or not path:
            raise InvalidArgumentError("--set", f"expected key=value, got {a!r}")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        node = data
        parts = path.split(".")
        for i, part in enumerate(parts):
            m = _INDEX.match(part)
            name, idx = (m.group(1), int(m.group(2))) if m else (part, None)
            if not isinstance(node, dict) or name not in node:
                raise InvalidArgumentError("--set", f"{path}: no such scenario key {name!r}")
            last = i == len(parts) - 1
            if idx is None:
                if last:
                    node[name] = value
                else:
                    node = node[name]
            else:
                seq = node[name]
                if not isinstance(seq, (list, tuple)) or idx >= len(seq):
                    raise InvalidArgumentError("--set", f"{path}: index {idx} out of range")
                seq = list(seq)
                node[name] = seq
                if last:
                    seq[idx] = value
                else:
                    node = seq[idx]
    return scenario_from_dict(data, source=scenario.source)


def _recorded(
    reader: BagReader,
) -> tuple[dict[int, np.ndarray], dict[int, int], dict[int, int], dict[int, int]]:
    """Recorded commands {frame_stamp_ns: twist (6,)} (first answer per frame, idle zeros excluded),
    {frame_stamp_ns: now_ns}, {frame_stamp_ns: robot/state stamp of the camera pose used} and
    {frame_stamp_ns: stamp of the newest state the prediction used (realtime)} from the diags."""
    cmds: dict[int, np.ndarray] = {}
    for _m, msg in reader.decoded("/control/cmd"):
        fs = msg.get("frame_stamp_ns")
        if fs is None or "no_frames" in (msg.get("flags") or []) or fs in cmds:
            continue
        cmds[int(fs)] = np.asarray(msg.get("twist"), dtype=float).reshape(6)
    nows: dict[int, int] = {}
    pose_sources: dict[int, int] = {}
    motion_sources: dict[int, int] = {}
    for _m, msg in reader.decoded("/control/diag"):
        fs = msg.get("frame_stamp_ns")
        if fs is not None and int(fs) not in nows:
            nows[int(fs)] = int(msg.get("stamp_ns", fs))
            if isinstance(msg.get("camera_pose_stamp_ns"), int):
                pose_sources[int(fs)] = msg["camera_pose_stamp_ns"]
            if isinstance(msg.get("motion_pose_stamp_ns"), int):  # the newest state it predicted with
                motion_sources[int(fs)] = msg["motion_pose_stamp_ns"]
    return cmds, nows, pose_sources, motion_sources


def _states(reader: BagReader) -> list[tuple[int, dict]]:
    """The recorded robot/state messages, sorted by stamp: (stamp_ns, message)."""
    out = []
    for _m, msg in reader.decoded("/robot/state"):
        if isinstance(msg.get("stamp_ns"), int):
            out.append((msg["stamp_ns"], msg))
    out.sort(key=lambda x: x[0])
    return out


def _feed(
    core,
    decoder,
    frames,
    nows: dict,
    pose_sources: dict,
    motion_sources: dict,
    states: list,
    clock,
    controller,
    duration_s,
):
    """Feed the recorded feature frames to ``core`` as the live service did (same frames, same "now",
    the same camera-pose source). -> (new commands {frame_stamp_ns: twist}, the control/cmd messages
    [(receive time [ns], message)], the core's diags {frame_stamp_ns: ControlDiag}, frames skipped,
    frames dropped by the core, first and last capture)."""
    from control_host.camera_pose import CameraPoseTrack

    poses = CameraPoseTrack()
    next_state = 0
    new: dict[int, np.ndarray] = {}
    sent: list[tuple[int, dict]] = []  # (receive time of the frame [ns], control/cmd message)
    diags = {}
    skipped = dropped = 0
    first_cap = last_cap = None
    for m in frames:
        dec = decoder.decode(m.payload, m.attachment)
        if dec is None:
            continue
        _seq, cap, records = dec
        first_cap = cap if first_cap is None else first_cap
        if duration_s is not None and (cap - first_cap) * 1e-9 > duration_s:
            break
        if nows and cap not in nows:
            skipped += 1  # the live service never gave this frame to its core
            continue
        last_cap = cap
        src = pose_sources.get(cap)  # the live choice; -1: it dead-reckoned
        newest = motion_sources.get(cap)
        upto = cap if newest is None else max(cap, newest)
        while next_state < len(states) and states[next_state][0] <= upto:  # states up to the capture
            poses.add_state(states[next_state][1])  # (or the newest state the live core used)
            next_state += 1
        now = nows.get(cap, cap if clock == Clock.LOCKSTEP else m.log_time_ns)
        pose = None if src == -1 else poses.at(cap, src)
        latest = None if newest is None else poses.at(newest, newest)
        out = core.on_frame(records, cap, now, pose, latest)
        diags[cap] = out.diag
        if out.publish:
            new[cap] = np.asarray(out.twist, dtype=float)
            msg = {"session": 0, "seq": len(sent) + 1, "stamp_ns": int(now), "frame_stamp_ns": int(cap)}
            msg.update(twist=[float(v) for v in out.twist], controller=controller, flags=list(out.flags))
            sent.append((m.log_time_ns, msg))
        else:
            dropped += 1
    return new, sent, diags, skipped, dropped, first_cap, last_cap


def _comparison(new: dict, cmds: dict, first_cap: int | None, last_cap: int | None) -> dict:
    """The new commands against the recorded ones, frame by frame (same frame_stamp_ns) [m/s, rad/s]."""
    both = sorted(set(new) & set(cmds))
    diff = np.array([new[k] - cmds[k] for k in both]).reshape(-1, 6)
    per = {
        c: {
            "max_abs": float(np.max(np.abs(diff[:, i]))) if both else None,
            "rms": float(np.sqrt(np.mean(diff[:, i] ** 2))) if both else None,
        }
        for i, c in enumerate(COMPONENTS)
    }
    return {
        "commands_compared": len(both),
        "commands_only_recorded": len(
            [k for k in cmds if k not in new and first_cap is not None and first_cap <= k <= last_cap]
        ),
        "commands_only_new": len([k for k in new if k not in cmds]),
        "max_abs_diff": float(np.max(np.abs(diff))) if both else None,
        "rms_diff": float(np.sqrt(np.mean(diff**2))) if both else None,
        "per_component": per,
    }


def rerun_bag(
    reader: BagReader,
    controller: str | None = None,
    scenario=None,
    sets: Sequence[str] = (),
    duration_s: float | None = None,
    progress: bool = False,
    return_commands: bool = False,
    output: str | Path | None = None,
    return_diags: bool = False,
) -> dict:
    """Rerun the bag's feature frames through a fresh ControlCore; returns the comparison summary
    (plus ``commands`` {frame_stamp_ns: twist (6,)} of the rerun if ``return_commands``, ``diags``
    {frame_stamp_ns: ControlDiag} if ``return_diags``). ``output``:
    also write the new commands, as the control service would have sent them, to a bag there (for
    ``sightline bag diff``)."""
    from tqdm import tqdm

    from common.wire.features import FrameDecoder
    from control_host.core import ControlCore

    base = scenario or bag_scenario(reader)
    sc = apply_sets(base, sets)
    rec_controller = recorded_controller(reader)
    controller = controller or rec_controller or "hierarchical"
    clock = clock_of(reader)
    cmds, nows, pose_sources, motion_sources = _recorded(reader)
    key = reader.key_for("/perception/features")
    frames = list(reader.messages([key])) if key else []
    core = ControlCore(sc, controller, mpc_threaded=False)
    decoder = FrameDecoder(known_ids=set(core.sizes), allow_duplicates=True)  # as control_host/service.py
    t0 = time.perf_counter()
    try:
        frames_in = tqdm(frames, desc="rerun", unit="frame", disable=not progress, leave=False)
        fed = _feed(
            core,
            decoder,
            frames_in,
            nows,
            pose_sources,
            motion_sources,
            _states(reader),
            clock,
            controller,
            duration_s,
        )
    finally:
        core.close()
    new, sent, diags, skipped, dropped, first_cap, last_cap = fed
    out = {
        "bag": str(reader.path),
        "scenario": sc.name,
        "controller": controller,
        "recorded_controller": rec_controller,
        "clock": clock,
        "set": list(sets),
        "frames": len(frames),
        "frames_fed": len(new) + dropped,
        "frames_skipped_unhandled_live": skipped,
        "frames_dropped_by_core": dropped,
        "decode_rejected": dict(decoder.rejected),
        "commands_recorded": len(cmds),
        "commands_new": len(new),
        **_comparison(new, cmds, first_cap, last_cap),
        "wall_s": time.perf_counter() - t0,
    }
    if return_commands:
        out["commands"] = new
    if return_diags:
        out["diags"] = diags
    if output is not None:
        out["output"] = str(_write_commands(reader, output, sc, controller, sets, sent))
    return out


def _write_commands(reader: BagReader, output, scenario, controller: str, sets, sent) -> Path:
    """The rerun's commands as a bag: the recorded header (+ ``derived_by``), the scenario rerun."""
    from common.recording.bag import BagWriter
    from common.recording.summary import robot_id_of
    from common.wire import protocol
    from common.wire.keys import Keys

    key = reader.key_for("/control/cmd") or Keys(robot_id_of(reader)).control_cmd
    header = {k: v for k, v in reader.info.items() if k != "created_ns"}
    header.update(derived_from=str(reader.path), derived_by="sightline rerun", controller=controller)
    header["set"] = " ".join(sets)
    with BagWriter(output, header, scenario) as w:
        for log_ns, msg in sent:
            w.write(key, protocol.pack(msg), log_ns)
    return Path(output)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", help="recording (.mcap)")
    parser.add_argument(
        "--controller",
        choices=Controller.values(),
        default=None,
        help="controller to rerun (default: the recorded one)",
    )
    parser.add_argument("--scenario", default=None, help="scenario if the bag has none in its metadata")
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="change a scenario parameter (dotted path, e.g. control.cbf.gamma=2)",
    )
    parser.add_argument("--duration", type=float, default=None, metavar="S", help="only the first S seconds")
    parser.add_argument("--summary", default=None, metavar="FILE.json", help="write the comparison here")
    parser.add_argument(
        "-o",
        "--output",
        default=None,
        metavar="FILE.mcap",
        help="write the new commands to a bag (for bag diff)",
    )


def run(args: argparse.Namespace) -> int:
    import sys

    from common.scenario import load_scenario

    with BagReader(args.file) as reader:
        sc = load_scenario(args.scenario) if args.scenario else None
        res = rerun_bag(
            reader, args.controller, sc, args.set, args.duration, sys.stderr.isatty(), output=args.output
        )
    if args.summary:
        Path(args.summary).parent.mkdir(parents=True, exist_ok=True)
        Path(args.summary).write_text(json.dumps(res, indent=1))
    mx, rms = res["max_abs_diff"], res["rms_diff"]
    print(
        f"{res['scenario']} / {res['controller']} (recorded: {res['recorded_controller']}, {res['clock']}): "
        f"{res['commands_compared']} commands compared, max |diff| "
        f"{'-' if mx is None else f'{mx:.3g}'}, rms {'-' if rms is None else f'{rms:.3g}'}"
    )
    for c, s in res["per_component"].items():
        if s["max_abs"] is not None:
            print(f"  {c}: max {s['max_abs']:.3g}  rms {s['rms']:.3g}")
    if args.summary:
        print(f"  summary: {args.summary}")
    if args.output:
        print(
            f"  commands: {res['output']} (compare: sightline bag diff {args.file} {res['output']} --keys '**/control/cmd')"
        )
    return 0
