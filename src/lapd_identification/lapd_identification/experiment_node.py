"""``lapd-experiment-node``: the identification experiment as a controller's proposals.

The experiment's input sequence (:class:`~lapd_identification.experiment.ExcitationProgram`:
the step experiment of Fig. 4 after the melt pool has formed) takes the ancillary loop's
place in the graph: it answers every pyrometer sample with a proposal on
``/lapd/ancillary/proposal`` stamped with the sample's stamp, and the supervisor, the only
publisher of the actuator topics, checks, clamps, rate-limits and gates it with every
interlock of a run (start service, ignition, sensor staleness, proposal silence, FAULT).
The supervisor runs with ``require_plans:=false``: there are proposals but no plans.

It answers in IDLE and RUN_UP too (the supervisor's start interlock needs a control loop
that hears the sensors).  It reads ``/lapd/supervisor/state`` (latched) and exits 0 once the
supervisor reaches DONE after a DEPOSIT, 3 when it reports FAULT, so a launch script waits
for it as it waits for the run monitor.  It writes ``experiment_run.json`` into ``out_dir``
(if given): the stamp of the first melt-pool sample and of each segment's start.

Parameters: :class:`ExperimentNodeSettings` (the experiment file, the program's rate limits,
``out_dir``), ``params_file`` (the model file: T_m and the actuator box U, which the
experiment must lie in) and ``realtime_priority``; ``ros2 param describe`` shows each.  A
bad parameter or experiment: exit 2.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path

import rclpy
from geometry_msgs.msg import Vector3Stamped
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from sensor_msgs.msg import JointState, Temperature
from std_msgs.msg import String

from lapd_identification.experiment import ExcitationProgram, ProgramRates, load_experiment
from lapd_model.parameters import load_model_parameters
from lapd_model.settings import setting, settings_of
from lapd_model.validation import ConfigError
from lapd_msgs_py import packing, qos, topics
from lapd_msgs_py.dds import apply_loopback_profile
from lapd_msgs_py.executor import LeanExecutor
from lapd_msgs_py.lifeline import die_with_launcher
from lapd_msgs_py.node_params import (
    NODE_OPTIONS,
    declare_realtime_priority,
    declare_run_parameters,
    declare_settings,
    enter_realtime_priority,
)
from lapd_msgs_py.shutdown import quiesce_signals

NODE_NAME = "lapd_experiment"
EXIT_DONE, EXIT_FAULT = 0, 3


@dataclass(frozen=True)
class ExperimentNodeSettings(ProgramRates):
    """The parameters of ``lapd-experiment-node`` beside the shared ``params_file`` and
    ``realtime_priority`` (:mod:`lapd_msgs_py.node_params`): the program's rate limits
    (:class:`~lapd_identification.experiment.ProgramRates`) and the experiment's files."""

    experiment_file: str = setting("", doc="step experiment YAML ('' = the default experiment)")
    out_dir: str = setting("", doc="folder for experiment_run.json ('' = none)")


class ExperimentNode(Node):
    """Proposals of the identification experiment, one per pyrometer sample."""

    def __init__(self, **kwargs) -> None:
        super().__init__(NODE_NAME, **{**NODE_OPTIONS, **kwargs})

        own = declare_settings(self, ExperimentNodeSettings)
        experiment_file, out_dir = own["experiment_file"], own["out_dir"]
        rates = ProgramRates(**{name: own[name] for name in settings_of(ProgramRates)})
        params_file = declare_run_parameters(self, ("params_file",))["params_file"]
        self.realtime_priority = declare_realtime_priority(self)
        try:
            params = load_model_parameters(params_file or None)
        except ConfigError as exc:
            raise ConfigError(f"parameter params_file = {params_file!r}: {exc}") from None
        try:
            experiment = load_experiment(experiment_file or None)
        except ConfigError as exc:
            raise ConfigError(f"parameter experiment_file = {experiment_file!r}: {exc}") from None
        problems = experiment.check(params)
        if problems:
            raise ConfigError(f"parameter experiment_file = {experiment_file!r}: " + "; ".join(problems))
        try:
            self.program = ExcitationProgram(experiment, params.melting_temperature_K, rates)
        except ConfigError as exc:
            raise ConfigError(f"parameter {exc}") from None
        self._out = Path(out_dir) if out_dir else None
        self.exit_code: int | None = None
        self._deposited = False
        self._position_m: float | None = None
        self._velocity_m_per_s = 0.0
        self._stage_stamp_s = 0.0
        self._last_stamp_ns = -1
        self._segment_starts: list[float] = []
        self._proposal_pub = self.create_publisher(Vector3Stamped, topics.ANCILLARY_PROPOSAL_TOPIC,
                                                   qos.command_qos())
        self.create_subscription(Temperature, topics.PYROMETER_TOPIC, self._on_temperature, qos.sensor_qos())
        self.create_subscription(JointState, topics.STAGE_TOPIC, self._on_stage, qos.sensor_qos())
        self.create_subscription(String, topics.SUPERVISOR_STATE_TOPIC, self._on_state, qos.latched_qos())
        self.get_logger().info(
            f"experiment: {len(experiment.segments)} segments, {experiment.duration_s:.2f} s after the melt pool "
            f"forms (T > {params.melting_temperature_K:g} K); rate limits {rates.max_power_rate_W_per_s:g} W/s, "
            f"{rates.max_speed_rate_m_per_s2:g} m/s^2")

    def _on_stage(self, msg: JointState) -> None:
        try:
            self._position_m, self._velocity_m_per_s, self._stage_stamp_s = packing.stage_from_msg(msg)
        except ValueError:
            return  # the supervisor faults on a malformed stage sample

    def _on_temperature(self, msg: Temperature) -> None:
        temperature_K, stamp_s = packing.temperature_from_msg(msg)
        stamp_ns = int(round(stamp_s * 1e9))
        if stamp_ns <= self._last_stamp_ns:
            return  # a re-published (lockstep) or reordered sample: answered already
        self._last_stamp_ns = stamp_ns
        position = self._position_m
        if position is not None:
            # the stage position at the pyrometer's stamp (the CCD/stage may run at another rate)
            position += self._velocity_m_per_s * max(stamp_s - self._stage_stamp_s, 0.0)
        before = self.program.segment
        power, speed = self.program.answer(stamp_s, temperature_K, position)
        if self.program.segment != before:
            self._segment_starts.append(stamp_s)
            seg = self.program.experiment.segments[self.program.segment]
            self.get_logger().info(
                f"segment {self.program.segment + 1}/{len(self.program.experiment.segments)}: "
                f"q = {seg.power_W:g} W, v = {seg.speed_m_per_s * 1e3:g} mm/s"
                + (" (melt pool formed)" if before < 0 else ""))
        self._proposal_pub.publish(packing.proposal_msg(power, speed, position if position is not None else 0.0,
                                                        stamp_s))

    def _on_state(self, msg: String) -> None:
        state = packing.state_from_msg(msg)
        if state == "DEPOSIT":
            self._deposited = True
        elif state == "FAULT":
            self.get_logger().error("the supervisor reported FAULT: experiment ended (laser off)")
            self.exit_code = EXIT_FAULT
        elif state == "DONE" and self._deposited:
            if self.program.phase != "done":
                self.get_logger().warning(
                    f"the track ended in phase {self.program.phase} (segment {self.program.segment + 1}): "
                    f"the experiment is incomplete")
            self.get_logger().info("experiment done")
            self.exit_code = EXIT_DONE

    def write_summary(self) -> None:
        if self._out is None:
            return
        summary = {
            "melt_pool_stamp_s": self.program.ignition_stamp_s,
            "segment_start_stamps_s": self._segment_starts,
            "phase": self.program.phase,
            "experiment": self.program.experiment.to_mapping(),
        }
        self._out.mkdir(parents=True, exist_ok=True)
        (self._out / "experiment_run.json").write_text(json.dumps(summary, indent=2) + "\n")


def main(args: list[str] | None = None) -> int:
    """Entry point of ``lapd-experiment-node``: 0 done, 3 FAULT, 1 interrupted, 2 bad input.

    It publishes no actuator topic, so rclpy's own SIGINT/SIGTERM handling is enough: the
    supervisor sees the proposals stop and faults on their silence (laser off).
    """
    die_with_launcher()  # SIGTERM when the launch script is gone (lapd_msgs_py.lifeline)
    apply_loopback_profile()  # before rclpy.init: lapd's profile does LOCALHOST (lapd_msgs_py.dds)
    rclpy.init(args=args)
    node = None
    rc = 1
    try:
        node = ExperimentNode()
        enter_realtime_priority(node, node.realtime_priority)
        executor = LeanExecutor(node)
        while node.exit_code is None:
            if not node.context.ok():
                raise ExternalShutdownException()
            executor.spin_once(timeout_sec=0.05)
        rc = node.exit_code
    except ConfigError as exc:
        print(f"lapd-experiment-node: invalid configuration: {exc}", file=sys.stderr, flush=True)
        rc = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        rc = 1
    finally:
        quiesce_signals()  # rclpy's signal thread joined before teardown (lapd_msgs_py.shutdown)
        if node is not None:
            node.write_summary()
            node.destroy_node()
        rclpy.try_shutdown()
    return rc


if __name__ == "__main__":
    sys.exit(main())
