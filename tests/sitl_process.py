"""Start `cmpc sitl` as a real process on free loopback ports, and always stop it."""

from __future__ import annotations

import contextlib
import signal
import subprocess
from dataclasses import dataclass

from ground.launch import CMPC, Sitl
from ground.ports import free_udp_ports


@dataclass
class SitlPorts:
    offboard: int       # where MAVSDK listens (udpin)
    offboard_bind: int  # where the vehicle's offboard link listens
    gcs: int            # where a ground station listens
    gcs_bind: int
    proc: subprocess.Popen
    stderr: str = ""

    @property
    def mavsdk_url(self) -> str:
        return f"udpin://127.0.0.1:{self.offboard}"


@contextlib.contextmanager
def sitl_process(*extra: str, airborne: bool = True, spawn: str = "0,0,-10", timeout_s: float = 5.0):
    offboard, offboard_bind, gcs, gcs_bind = free_udp_ports(4)
    what = Sitl([float(v) for v in spawn.split(",")], offboard, offboard_bind, gcs, gcs_bind, airborne=airborne,
                extra=extra)
    proc = subprocess.Popen([*CMPC, *what.argv()], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    ports = SitlPorts(offboard, offboard_bind, gcs, gcs_bind, proc)
    try:
        yield ports
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        try:
            _, ports.stderr = proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            _, ports.stderr = proc.communicate()
            raise AssertionError(f"cmpc sitl did not stop within {timeout_s} s of SIGTERM") from None
