"""netcheck's lab set-up: the options, the scenario override file, every process's command line.

Addresses and ports of the three namespace hosts and the relays are described in common/ops/netcheck.py.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tomllib
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path

import tomli_w

from common.ops.netns import NetnsLab
from common.ops.procs import sightline_command
from common.resources import project_dir
from common.scenario import load_scenario
from common.wire.keys import Keys

DEPLOY_DIR = project_dir("deploy")  # Zenoh profiles per role
CMD_PORT, FEATURE_PORT = 7447, 7448  # control host: TCP (rel=1) and UDP (rel=0) listeners
PROBE_TCP_PORT, PROBE_UDP_PORT = 7457, 7458
ROBOT_PORT, MONITOR_PORT = 7447, 7467
RELAY_PORTS = (17448, 17458)  # root namespace: relay to control, relay to probe
FEATURE_UDP_PORTS = (FEATURE_PORT, PROBE_UDP_PORT)  # what the feature frames reach the control host on
# the robot is the arm's realtime controller: its watchdog must fire on time even when this machine's
# other processes starve it of CPU (a real FR3 controller runs SCHED_FIFO on an RT kernel)
RT_PRIORITY = 20  # SCHED_RR priority of the robot process (1-99)


@dataclass
class NetcheckOptions:
    scenario: str = "three-static"
    controller: str = "hierarchical"
    perception: str = "synthetic"
    clock: str = "realtime"
    loss_pct: float = 0.0
    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    reorder_pct: float = 0.0
    duplicate_pct: float = 0.0
    cut_after_s: float | None = None  # sim time of the feature-link cut [s]
    kill_control_at_s: float | None = None  # sim time at which the control host is killed [s]
    restart_control_after_s: float = 0.5  # wall time until it is started again [s]
    end_after_resume_s: float | None = (
        None  # end the run this long after the restarted control's first command
    )
    duration_s: float | None = None
    # the UDP ports the loss rule matches at the control host: the feature ports; naming another port
    # misdirects the rule, and the run must then fail as "impairment not applied" (--loss-port)
    loss_ports: tuple[int, ...] = FEATURE_UDP_PORTS
    overrides: dict = field(default_factory=dict)  # scenario keys to override, {"estimator": {...}}
    timeout_s: float | None = None
    log_dir: str | None = None
    robot_id: str = "fr3"


def scenario_override_file(scenario: str, overrides: dict, duration_s: float | None, out_dir: Path) -> Path:
    """Write ``scenario`` with ``overrides`` merged (and the duration) to a TOML file; returns its path."""
    src = Path(load_scenario(scenario).source or scenario)
    data = tomllib.loads(src.read_text())

    def merge(dst: dict, over: dict) -> None:
        for k, v in over.items():
            if isinstance(v, dict) and isinstance(dst.get(k), dict):
                merge(dst[k], v)
            else:
                dst[k] = v

    merge(data, overrides)
    if duration_s is not None:
        data["duration_s"] = float(duration_s)
    out = Path(out_dir) / f"{data.get('name', 'scenario')}-netcheck.toml"
    out.write_text(tomli_w.dumps(data))
    load_scenario(out)  # validate now, not in three services
    return out


@cache
def realtime_scheduling() -> list[str]:
    """The prefix that runs a process under SCHED_RR (``chrt``; the robot here), or [] where not permitted.

    Without it a loaded machine (load ~12 on 2 cores) starved the robot process for 100+ ms right after
    a cut: its watchdog fired late and the arm stopped 231 ms after the cut instead of ~120 ms.
    """
    argv = ["chrt", "--rr", str(RT_PRIORITY)]
    if shutil.which("chrt") is None or subprocess.run([*argv, "true"], capture_output=True).returncode:
        return []
    return argv


def _robot_argv(opts: NetcheckOptions, lab: NetnsLab, scen: list) -> list:
    R = lab.ip("robot")
    args = [*scen, "--clock", opts.clock, "--start-wait", "30", "-c", DEPLOY_DIR / "robot.json5"]
    args += ["-l", f"tcp/{R}:{ROBOT_PORT}", "--robot-id", opts.robot_id]
    return lab.exec_argv("robot", [*realtime_scheduling(), *sightline_command("robot", args)])


def _control_argv(opts: NetcheckOptions, lab: NetnsLab, scen: list) -> list:
    C, R = lab.ip("control"), lab.ip("robot")
    args = [*scen, "--clock", opts.clock, "--controller", opts.controller, "-c", DEPLOY_DIR / "control.json5"]
    args += ["-l", f"tcp/{C}:{CMD_PORT}?rel=1", "-l", f"udp/{C}:{FEATURE_PORT}?rel=0"]
    args += ["-e", f"tcp/{R}:{ROBOT_PORT}", "--robot-id", opts.robot_id]
    return lab.exec_argv("control", sightline_command("control", args))


def _probe_argv(lab: NetnsLab, keys: Keys, probe_out: Path) -> list:
    """The feature probe, in the control host: stamps every frame on arrival (``--probe``)."""
    C = lab.ip("control")
    spec = {
        "listen": [f"tcp/{C}:{PROBE_TCP_PORT}?rel=1", f"udp/{C}:{PROBE_UDP_PORT}?rel=0"],
        "key": keys.perception_features,
        "alive": keys.liveliness("netprobe"),
        "out": str(probe_out),
    }
    return lab.exec_argv(
        "control", [sys.executable, "-m", "common.ops.netcheck", "--probe", json.dumps(spec)]
    )


def _perception_argv(opts: NetcheckOptions, lab: NetnsLab, scen: list, tcp_too: bool) -> list:
    """The edge: UDP (best effort) to control and probe through the relays; TCP to them too when
    nothing is impaired (the deploy/ topology); TCP to the robot and the monitor."""
    C, R, B = lab.ip("control"), lab.ip("robot"), lab.bridge_ip
    # the edge stamps each frame's publish time on the run's clock (rig latency): in lockstep capture +
    # latency in sim time, else the control host reads a wall-clock publish stamp against a sim-time
    # capture and drops every frame as stale
    args = [*scen, "--clock", opts.clock, "--pipeline", opts.perception, "-c", DEPLOY_DIR / "edge.json5"]
    args += ["-e", f"udp/{B}:{RELAY_PORTS[0]}?rel=0", "-e", f"udp/{B}:{RELAY_PORTS[1]}?rel=0"]
    if tcp_too:
        args += ["-e", f"tcp/{C}:{CMD_PORT}?rel=1", "-e", f"tcp/{C}:{PROBE_TCP_PORT}?rel=1"]
    args += ["-e", f"tcp/{R}:{ROBOT_PORT}", "-e", f"tcp/{B}:{MONITOR_PORT}", "--robot-id", opts.robot_id]
    return lab.exec_argv("edge", sightline_command("perception", args))


def _relay_argv(opts: NetcheckOptions, lab: NetnsLab, i: int, relay_loss: float) -> list:
    """Relay i in the root namespace: bridge port RELAY_PORTS[i] -> the control host's UDP port."""
    up = (FEATURE_PORT, PROBE_UDP_PORT)[i]
    return [
        *realtime_scheduling(),  # the relay stands for the network: a loaded host must not delay it more
        sys.executable,
        "-m",
        "common.ops.relay",
        "--proto",
        "udp",
        "--listen",
        f"{lab.bridge_ip}:{RELAY_PORTS[i]}",
        "--upstream",
        f"{lab.ip('control')}:{up}",
        "--delay-ms",
        str(opts.delay_ms),
        "--jitter-ms",
        str(opts.jitter_ms),
        "--reorder-pct",
        str(opts.reorder_pct),
        "--duplicate-pct",
        str(opts.duplicate_pct),
        "--loss-pct",
        str(relay_loss),
        "--seed",
        str(11 + i),
    ]


def service_argv(
    opts: NetcheckOptions,
    lab: NetnsLab,
    scen_file: Path,
    keys: Keys,
    probe_out: Path,
    tcp_too: bool,
    relay_loss: float,
) -> dict[str, list]:
    """The command line of every process of the lab run: robot, control, probe, perception, relay0/1."""
    scen = ["--scenario", str(scen_file)]
    return {
        "robot": _robot_argv(opts, lab, scen),
        "control": _control_argv(opts, lab, scen),
        "probe": _probe_argv(lab, keys, probe_out),
        "perception": _perception_argv(opts, lab, scen, tcp_too),
        **{f"relay{i}": _relay_argv(opts, lab, i, relay_loss) for i in range(len(RELAY_PORTS))},
    }


def _impaired(opts: NetcheckOptions) -> bool:
    """Whether the feature link is impaired in this run (a control-host kill is not a link impairment)."""
    return bool(
        opts.loss_pct
        or opts.delay_ms
        or opts.jitter_ms
        or opts.reorder_pct
        or opts.duplicate_pct
        or opts.cut_after_s is not None
    )
