"""``sightline run``: robot, perception and control as separate processes over Zenoh on this machine.

Topology: Zenoh peers on loopback, multicast scouting off; every process (the three services, the optional
recorder and this launcher's monitor session) listens on its own free ``tcp/127.0.0.1`` port and connects
to all the others. Start order: monitor, recorder, perception and control; when their liveliness tokens are
up, the robot (which starts the clock). The run ends when the robot reports ``finished`` (or a service dies,
or the time limit passes, or after ``--kill-control-at`` once the robot's watchdog has stopped it); then
every process is stopped (SIGTERM, SIGKILL after a grace period; also on Ctrl-C) and the summary JSON is
written (see common/recording/monitor.py for the fields).
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import logging
import math
import shlex
import signal
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from common.app.summary_json import write_summary
from common.modes import Clock, Controller, Perception
from common.ops.procs import ProcessGroup, sightline_command
from common.recording.monitor import RunMonitor
from common.rig import RIG_PRESETS
from common.scenario import scenario_for_run
from common.wire.keys import Keys
from common.wire.session import build_config, free_tcp_port

log = logging.getLogger("sightline.run")
TRANSPORTS = ("zenoh", "inproc")
LOOPBACK = "tcp/127.0.0.1:{}"


@dataclass
class RunOptions:
    """Everything one run needs (the CLI flags, usable from Python: tests and experiments)."""

    scenario: str
    controller: str = "hierarchical"
    perception: str = "synthetic"
    clock: str = "lockstep"
    record: str | None = None
    summary: str | None = None
    robot_id: str = "fr3"
    kill_control_at: float | None = None  # sim time at which to SIGKILL the control process [s]
    # robot: wall-clock wait for the control's answer before a dropout [s]. Lockstep is for reproducible runs,
    # so the launcher waits longer than the robot's own default (1 s): a busy machine must not change a run.
    lockstep_timeout: float | None = 3.0
    duration: float | None = None  # override the scenario's duration [s]
    timeout_s: float | None = None  # wall-clock limit of the whole run [s]
    log_dir: str | None = None
    progress: bool | None = None  # None: only on a terminal
    extra_args: dict[str, list[str]] = field(default_factory=dict)  # per-service extra CLI args
    seed: int | None = None  # run seed (overrides the scenario's; every random draw follows from it)
    rig: str | None = None  # replace the scenario's [rig] by a preset (hardware | ideal)
    transport: str = (
        "zenoh"  # zenoh: separate processes; inproc: one process, lockstep only (common/app/inproc.py)
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", required=True, help="shipped scenario name or TOML file")
    parser.add_argument("--controller", choices=Controller.values(), default=Controller.HIERARCHICAL.value)
    parser.add_argument("--perception", choices=Perception.values(), default=Perception.SYNTHETIC.value)
    parser.add_argument("--clock", choices=Clock.values(), default=Clock.LOCKSTEP.value)
    parser.add_argument("--record", metavar="FILE.mcap", help="record every sample with `sightline record`")
    parser.add_argument(
        "--images",
        action="store_true",
        help="rendered perception: the edge publishes its frames (JPEG, half size) and the recording keeps them",
    )
    parser.add_argument(
        "--record-args",
        default="",
        metavar="ARGS",
        help="more `sightline record` flags, e.g. '--snapshot 3' or '--split-duration 60' (with --record)",
    )
    parser.add_argument("--summary", metavar="FILE.json", help="write the run summary here")
    parser.add_argument("--robot-id", default="fr3", help="robot namespace sightline/<robot-id>/...")
    parser.add_argument(
        "--kill-control-at", type=float, metavar="S", help="SIGKILL the control at sim time S"
    )
    parser.add_argument(
        "--lockstep-timeout",
        type=float,
        metavar="S",
        help="robot: wall-clock wait for the control's answer before a dropout [s] (default 3)",
    )
    parser.add_argument("--duration", type=float, metavar="S", help="override the scenario duration [s]")
    parser.add_argument("--timeout", type=float, metavar="S", help="wall-clock limit of the run [s]")
    parser.add_argument("--log-dir", metavar="DIR", help="service logs (default: a temporary directory)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--seed", type=int, metavar="N", help="run seed (overrides the scenario's seed)")
    parser.add_argument("--rig", choices=RIG_PRESETS, help="replace the scenario's [rig] by a preset")
    parser.add_argument(
        "--transport",
        choices=TRANSPORTS,
        default="zenoh",
        help="zenoh: services as processes over Zenoh; inproc: the same code in one process (lockstep)",
    )


def _options_from_args(args: argparse.Namespace) -> RunOptions:
    return RunOptions(
        scenario=args.scenario,
        controller=args.controller,
        perception=args.perception,
        clock=args.clock,
        record=args.record,
        summary=args.summary,
        robot_id=args.robot_id,
        kill_control_at=args.kill_control_at,
        lockstep_timeout=args.lockstep_timeout or 3.0,
        duration=args.duration,
        timeout_s=args.timeout,
        log_dir=args.log_dir,
        progress=False if args.no_progress else None,
        seed=args.seed,
        rig=args.rig,
        transport=args.transport,
        extra_args={
            **({"perception": ["--publish-images"]} if args.images else {}),
            **({"record": shlex.split(args.record_args)} if args.record_args else {}),
        },
    )


def _zenoh_flags(me: str, ports: dict[str, int], robot_id: str) -> list[str]:
    flags = ["-m", "peer", "-l", LOOPBACK.format(ports[me])]
    for other, port in ports.items():
        if other != me:
            flags += ["-e", LOOPBACK.format(port)]
    return flags + ["--robot-id", robot_id]


def recorder_available() -> bool:
    return importlib.util.find_spec("common.recording.record") is not None


def _wait_alive(session, keys: Keys, services: list[str], timeout_s: float, pg: ProcessGroup) -> list[str]:
    """Wait until each service's liveliness token is up. Returns the ones still missing."""
    missing = list(services)
    end = time.monotonic() + timeout_s
    while missing and time.monotonic() < end:
        for name in list(missing):
            replies = session.liveliness().get(keys.liveliness(name), timeout=0.5)
            if any(getattr(r, "ok", None) is not None for r in replies):
                missing.remove(name)
        dead = [s.name for s in pg.dead()]
        if dead:
            break
        if missing:
            time.sleep(0.1)
    return missing


def _service_argv(opts: RunOptions, scen_arg: str, duration: float, record: bool) -> dict[str, list[str]]:
    """The command line of each service of the run (and of the recorder when ``record``)."""
    run_args = (["--seed", str(opts.seed)] if opts.seed is not None else []) + (
        ["--rig", opts.rig] if opts.rig else []
    )
    common_args = ["--scenario", scen_arg, "--clock", opts.clock, *run_args]
    argv = {
        "perception": sightline_command("perception", [*common_args, "--pipeline", opts.perception]),
        "control": sightline_command("control", [*common_args, "--controller", opts.controller]),
        "robot": sightline_command(
            "robot",
            [*common_args, "--start-wait", "30"]
            + (["--duration", str(duration)] if opts.duration else [])
            + (["--lockstep-timeout", str(opts.lockstep_timeout)] if opts.lockstep_timeout else []),
        ),
    }
    if record:
        meta = [f"controller={opts.controller}", f"perception={opts.perception}", f"clock={opts.clock}"]
        args = ["-o", opts.record, "--scenario", scen_arg, *run_args]
        argv["record"] = sightline_command("record", args + [x for m in meta for x in ("--meta", m)])
    return argv


def _services_report(pg: ProcessGroup) -> dict:
    """What each service process did (the summary's ``services``): argv, pid, exit code, log tail on failure."""
    return {
        n: {
            "argv": s.argv,
            "pid": s.pid,
            "returncode_before_stop": s.returncode(),
            "log_tail": s.log_tail(8) if s.returncode() not in (None, 0) else "",
        }
        for n, s in pg.services.items()
    }


def run_loop(opts: RunOptions) -> dict:
    """Run one scenario end to end; returns the summary (also written to ``opts.summary``)."""
    if opts.transport == "inproc":
        from common.app.inproc import run_inproc

        return run_inproc(opts)
    import zenoh

    scenario = scenario_for_run(opts.scenario, opts.seed, opts.rig)
    scen_arg = scenario.source or opts.scenario
    duration = opts.duration or scenario.duration_s
    keys = Keys(opts.robot_id)
    names = ["monitor", "perception", "control", "robot"] + (["record"] if opts.record else [])
    if opts.record and not recorder_available():
        log.warning("`sightline record` is not available in this build; running without a recording")
        names.remove("record")
    ports = {n: free_tcp_port() for n in names}
    log_dir = Path(opts.log_dir or tempfile.mkdtemp(prefix="sightline-run-"))
    argv = _service_argv(opts, scen_arg, duration, record="record" in names)
    env = {"MUJOCO_GL": "egl", "PYTHONUNBUFFERED": "1"}
    wall_limit = opts.timeout_s or (
        120.0 + 20.0 * duration * (4.0 if opts.perception == Perception.RENDERED else 1.0)
    )
    extra: dict = {
        "ended_by": None,
        "services": {},
        "log_dir": str(log_dir),
        "recording": None,
        "transport": "zenoh",
        "seed": scenario.seed,
        "rig": dataclasses.asdict(scenario.rig),
    }
    conf = build_config(
        "peer",
        [LOOPBACK.format(p) for n, p in ports.items() if n != "monitor"],
        [LOOPBACK.format(ports["monitor"])],
    )
    session = zenoh.open(conf)
    monitor = RunMonitor(session, keys, scenario, opts.controller, opts.perception, opts.clock)
    t_wall0 = time.monotonic()
    try:
        with ProcessGroup(log_dir, env=env) as pg:
            for name in ("record", "perception", "control"):
                if name in names:
                    pg.spawn(
                        name,
                        argv[name] + _zenoh_flags(name, ports, opts.robot_id) + opts.extra_args.get(name, []),
                    )
            wait_for = ["perception", "control"] + (["recorder"] if "record" in names else [])
            missing = _wait_alive(session, keys, wait_for, 60.0, pg)
            if missing:
                log.warning("no liveliness from %s after 60 s; starting the robot anyway", ", ".join(missing))
            pg.spawn(
                "robot",
                argv["robot"]
                + _zenoh_flags("robot", ports, opts.robot_id)
                + opts.extra_args.get("robot", []),
            )
            extra["ended_by"] = _supervise(opts, pg, monitor, duration, t_wall0 + wall_limit, extra)
            time.sleep(0.3)  # let the last truth/state samples arrive before the summary
            extra["services"] = _services_report(pg)
        if "record" in names:
            extra["recording"] = opts.record
    finally:
        summary = monitor.summary(extra | {"wall_time_s": time.monotonic() - t_wall0, "duration_s": duration})
        monitor.close()
        session.close()
        if opts.summary:
            write_summary(opts.summary, summary)
    return summary


def _supervise(
    opts: RunOptions, pg: ProcessGroup, monitor: RunMonitor, duration: float, deadline: float, info: dict
) -> str:
    """Wait for the end of the run; returns why it ended (``info`` gets ``control_killed_at_s``)."""
    from tqdm import tqdm

    bar = tqdm(
        total=round(duration, 2),
        unit="s",
        desc=f"{opts.scenario}/{opts.controller}",
        disable=(opts.progress is False) or (opts.progress is None and not sys.stderr.isatty()),
        bar_format="{l_bar}{bar}| {n:.1f}/{total:.1f} s sim [{elapsed}<{remaining}]",
    )
    killed_at = None
    try:
        while True:
            if monitor.finished.wait(timeout=0.1):
                return "finished"
            t = monitor.progress_s()
            bar.n = min(round(t, 2), bar.total)
            bar.refresh()
            if opts.kill_control_at is not None and killed_at is None and t >= opts.kill_control_at:
                pg["control"].kill()
                killed_at = t
                info["control_killed_at_s"] = t
                log.warning("killed the control process at sim t = %.2f s", t)
            if killed_at is not None and monitor.watchdog_stopped.is_set():
                return "watchdog_stopped_after_control_kill"
            dead = [s.name for s in pg.dead() if not (s.name == "control" and killed_at is not None)]
            if dead:
                return f"service_exited:{','.join(dead)}"
            if time.monotonic() > deadline:
                return "timeout"
    except KeyboardInterrupt:
        return "interrupted"
    finally:
        bar.close()


def _interrupt(signum, _frame):
    raise KeyboardInterrupt(f"signal {signum}")


def run(args: argparse.Namespace) -> int:
    opts = _options_from_args(args)
    signal.signal(signal.SIGTERM, _interrupt)  # SIGTERM (systemd, timeout) cleans up exactly like Ctrl-C
    summary = run_loop(opts)
    mins = summary["min_distance_px"]
    print(
        f"{summary['scenario']} / {summary['controller']}: ended by {summary['ended_by']} after "
        f"{summary['sim_time_s']:.2f} s sim ({summary['wall_time_s']:.1f} s wall)"
    )
    print(
        "  min distance [px]: "
        + ", ".join(f"{k}: {_fmt(v)}" for k, v in mins.items())
        + f"  (d_min {summary['d_min_px']:.0f}); violation {summary['violation_s']:.3f} s"
    )
    print(
        f"  final feature error {_fmt(summary['final_feature_error_px'])} px; target detected "
        f"{100 * summary['target_detected_fraction']:.1f} % of frames; dropouts {summary['counts']['dropouts']}"
    )
    lat = summary.get("latency_ms") or {}
    if any(v.get("n") for v in lat.values()):
        print(
            "  latency p50/p99 [ms]: "
            + ", ".join(
                f"{k.replace('_to_', '->')} {_fmt(v['p50'])}/{_fmt(v['p99'])}" for k, v in lat.items()
            )
        )
    if summary.get("final_camera_speed_mps") is not None:
        print(
            f"  final camera speed {1e3 * summary['final_camera_speed_mps']:.1f} mm/s; watchdog trips "
            f"{summary['counts']['watchdog_trips']}; CBF changed the command in "
            f"{100 * summary.get('cbf_changed_fraction', 0.0):.0f} % of frames"
        )
    if opts.summary:
        print(f"  summary: {opts.summary}")
    if summary["recording"]:
        print(f"  recording: {summary['recording']}")
    ok = summary["ended_by"] in ("finished", "watchdog_stopped_after_control_kill")
    return 0 if ok else 1


def _fmt(v) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.2f}"
