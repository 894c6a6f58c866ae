"""``lapd-supervisor-call``: press the supervisor's buttons from a shell or a script.

    lapd-supervisor-call start --until-accepted --timeout 60
    lapd-supervisor-call stop | abort | reset

Calls ``/lapd/supervisor/<request>`` (std_srvs/Trigger) and prints the reply.
``--until-accepted`` repeats a refused request every 0.2 s (the start interlock
refuses until the sensors, the ancillary loop and the NMPC are connected) until
it is accepted or ``--timeout`` expires.  Exit 0 accepted, 1 refused, 3 no answer
in time.
"""

from __future__ import annotations

import argparse
import sys
import time

import rclpy
from rclpy.executors import ExternalShutdownException
from std_srvs.srv import Trigger

from lapd_msgs_py import topics
from lapd_msgs_py.dds import apply_loopback_profile
from lapd_msgs_py.shutdown import quiesce_signals

SERVICES = {"start": topics.START_SERVICE, "stop": topics.STOP_SERVICE, "abort": topics.ABORT_SERVICE,
            "reset": topics.RESET_SERVICE}
RETRY_PERIOD_S = 0.2


def call(node, name: str, until_accepted: bool, timeout_s: float) -> int:
    """Call the service; returns the exit code (see the module docstring)."""
    client = node.create_client(Trigger, SERVICES[name])
    deadline = time.monotonic() + timeout_s
    last_message = None
    while time.monotonic() < deadline:
        if not client.wait_for_service(timeout_sec=min(1.0, max(deadline - time.monotonic(), 0.01))):
            continue
        future = client.call_async(Trigger.Request())
        rclpy.spin_until_future_complete(node, future, timeout_sec=max(deadline - time.monotonic(), 0.01))
        if not future.done() or future.result() is None:
            break
        reply = future.result()
        if reply.message != last_message:
            print(f"{name}: {'accepted' if reply.success else 'refused'}: {reply.message}", flush=True)
            last_message = reply.message
        if reply.success:
            return 0
        if not until_accepted:
            return 1
        time.sleep(RETRY_PERIOD_S)
    print(f"{name}: no accepting answer within {timeout_s:g} s", file=sys.stderr, flush=True)
    return 3


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="lapd-supervisor-call", description=__doc__.split("\n\n")[0])
    parser.add_argument("request", choices=sorted(SERVICES))
    parser.add_argument("--until-accepted", action="store_true", help="repeat a refused request")
    parser.add_argument("--timeout", type=float, default=30.0, help="give up after this long, s (default 30)")
    args = parser.parse_args(argv)
    if not args.timeout > 0.0:
        parser.error(f"--timeout = {args.timeout!r}: must be > 0 s")
    apply_loopback_profile()  # before rclpy.init: lapd's profile does LOCALHOST (lapd_msgs_py.dds)
    rclpy.init()
    node = rclpy.create_node("lapd_supervisor_call")
    try:
        return call(node, args.request, args.until_accepted, args.timeout)
    except (KeyboardInterrupt, ExternalShutdownException):
        return 130
    finally:
        quiesce_signals()  # rclpy's signal thread joined before teardown (lapd_msgs_py.shutdown)
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main())
