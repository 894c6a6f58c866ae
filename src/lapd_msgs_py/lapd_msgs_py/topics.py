"""Topic and service names of the lapd graph and their message types (docs/interfaces.md)."""

from __future__ import annotations

# Sensors: published by the plant (or a real cell's drivers).
PYROMETER_TOPIC = "/lapd/pyrometer/temperature"
CCD_TOPIC = "/lapd/ccd/layer_height"
STAGE_TOPIC = "/lapd/stage/joint_states"

# Actuators: published only by the supervisor, obeyed by the plant / drivers.
POWER_CMD_TOPIC = "/lapd/laser/power_cmd"
LASER_ENABLE_TOPIC = "/lapd/laser/enable"
SPEED_CMD_TOPIC = "/lapd/stage/speed_cmd"

# Internal.
DIAGNOSTICS_TOPIC = "/diagnostics"
NMPC_REFERENCE_TOPIC = "/lapd/nmpc/reference"
PLAN_REQUEST_TOPIC = "/lapd/nmpc/request"
ANCILLARY_PROPOSAL_TOPIC = "/lapd/ancillary/proposal"
ANCILLARY_SAMPLE_TOPIC = "/lapd/ancillary/sample"
TUBE_TOPIC = "/lapd/ancillary/tube"
#: The offset-free controller's drift estimate: state and covariance of its EKF, per sample.
ESTIMATOR_TOPIC = "/lapd/estimator/state"
SUPERVISOR_STATE_TOPIC = "/lapd/supervisor/state"
#: Multi-layer builds (docs/builds.md): the build's phase and layer, published by the supervisor.
BUILD_STATE_TOPIC = "/lapd/supervisor/build"

# Lockstep simulation only.
STEP_DONE_TOPIC = "/lapd/sim/step_done"
CLOCK_TOPIC = "/clock"

# Services (std_srvs/srv/Trigger).
START_SERVICE = "/lapd/supervisor/start"
STOP_SERVICE = "/lapd/supervisor/stop"
ABORT_SERVICE = "/lapd/supervisor/abort"
RESET_SERVICE = "/lapd/supervisor/reset"

#: Name of the single stage joint in ``sensor_msgs/JointState``.
STAGE_JOINT_NAME = "track"

SENSOR_TOPICS = (PYROMETER_TOPIC, CCD_TOPIC, STAGE_TOPIC)
ACTUATOR_TOPICS = (POWER_CMD_TOPIC, LASER_ENABLE_TOPIC, SPEED_CMD_TOPIC)
INTERNAL_TOPICS = (
    DIAGNOSTICS_TOPIC,
    NMPC_REFERENCE_TOPIC,
    PLAN_REQUEST_TOPIC,
    ANCILLARY_PROPOSAL_TOPIC,
    ANCILLARY_SAMPLE_TOPIC,
    TUBE_TOPIC,
    ESTIMATOR_TOPIC,
    SUPERVISOR_STATE_TOPIC,
    BUILD_STATE_TOPIC,
    STEP_DONE_TOPIC,
    CLOCK_TOPIC,
)
ALL_TOPICS = SENSOR_TOPICS + ACTUATOR_TOPICS + INTERNAL_TOPICS
ALL_SERVICES = (START_SERVICE, STOP_SERVICE, ABORT_SERVICE, RESET_SERVICE)

#: Topic -> ROS type name ("package/msg/Name").
TOPIC_TYPES: dict[str, str] = {
    PYROMETER_TOPIC: "sensor_msgs/msg/Temperature",
    CCD_TOPIC: "geometry_msgs/msg/PointStamped",
    STAGE_TOPIC: "sensor_msgs/msg/JointState",
    POWER_CMD_TOPIC: "std_msgs/msg/Float64",
    LASER_ENABLE_TOPIC: "std_msgs/msg/Bool",
    SPEED_CMD_TOPIC: "std_msgs/msg/Float64",
    DIAGNOSTICS_TOPIC: "diagnostic_msgs/msg/DiagnosticArray",
    NMPC_REFERENCE_TOPIC: "std_msgs/msg/Float64MultiArray",
    PLAN_REQUEST_TOPIC: "std_msgs/msg/Float64MultiArray",
    ANCILLARY_PROPOSAL_TOPIC: "geometry_msgs/msg/Vector3Stamped",
    ANCILLARY_SAMPLE_TOPIC: "std_msgs/msg/Float64MultiArray",
    TUBE_TOPIC: "std_msgs/msg/Float64MultiArray",
    ESTIMATOR_TOPIC: "std_msgs/msg/Float64MultiArray",
    SUPERVISOR_STATE_TOPIC: "std_msgs/msg/String",
    BUILD_STATE_TOPIC: "std_msgs/msg/Float64MultiArray",
    STEP_DONE_TOPIC: "std_msgs/msg/Header",
    CLOCK_TOPIC: "rosgraph_msgs/msg/Clock",
}

#: Service -> ROS type name.
SERVICE_TYPES: dict[str, str] = {name: "std_srvs/srv/Trigger" for name in ALL_SERVICES}
