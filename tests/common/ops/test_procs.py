"""ProcessGroup: services in their own process groups, stopped with their children, no orphans."""

import os
import signal
import subprocess
import sys
import textwrap
import time

from common.ops.procs import ProcessGroup, pid_alive, sightline_command

SPAWN_GRANDCHILD = textwrap.dedent(
    """
    import subprocess, sys, time
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    print("grandchild", child.pid, flush=True)
    time.sleep(60)
    """
)


def _wait(pred, timeout=20.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.02)
    return pred()


def _grandchild_pid(log_path) -> int:
    assert _wait(lambda: "grandchild" in log_path.read_text())
    return int(log_path.read_text().split()[1])


def test_stop_terminates_service_and_its_children(tmp_path):
    with ProcessGroup(tmp_path) as pg:
        svc = pg.spawn("svc", [sys.executable, "-c", SPAWN_GRANDCHILD])
        gc = _grandchild_pid(svc.log_path)
        assert svc.alive() and pid_alive(gc)
        assert os.getpgid(svc.pid) == svc.pid != os.getpgid(0)  # own group
    assert not svc.alive()
    assert _wait(lambda: not pid_alive(gc))


def test_sigterm_ignoring_service_is_killed_after_grace(tmp_path):
    code = "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); print('up', flush=True); time.sleep(60)"
    pg = ProcessGroup(tmp_path)
    svc = pg.spawn("stubborn", [sys.executable, "-c", code])
    assert _wait(lambda: "up" in svc.log_path.read_text())
    t0 = time.monotonic()
    rc = pg.stop_all(grace_s=0.5)["stubborn"]
    assert rc == -signal.SIGKILL
    assert time.monotonic() - t0 < 6.0


def test_children_die_when_the_launcher_is_killed(tmp_path):
    launcher = textwrap.dedent(
        f"""
        import sys, time
        from common.ops.procs import ProcessGroup
        pg = ProcessGroup({str(tmp_path)!r})
        s = pg.spawn("svc", [sys.executable, "-c", "import time; time.sleep(60)"])
        print("child", s.pid, flush=True)
        time.sleep(60)
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", launcher], stdout=subprocess.PIPE, text=True)
    child = int(proc.stdout.readline().split()[1])
    assert pid_alive(child)
    proc.kill()  # SIGKILL: no cleanup code runs in the launcher
    proc.wait()
    assert _wait(lambda: not pid_alive(child))


def test_sightline_command_uses_this_interpreter():
    argv = sightline_command("control", ["--controller", "ibvs"])
    assert argv[:3] == [sys.executable, "-m", "common.app.cli"]
    assert argv[3:] == ["control", "--controller", "ibvs"]
