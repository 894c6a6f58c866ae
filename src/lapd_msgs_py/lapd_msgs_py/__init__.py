"""lapd interface contract: topic names, QoS profiles, units and message packing.

Modules (import them explicitly; nothing is re-exported here):

``topics``
    Topic and service names, their message types.
``qos``
    The QoS profile of every topic.
``units``
    K <-> deg C (REP 103 wire convention for ``sensor_msgs/Temperature``).
``time``
    ``builtin_interfaces/Time`` <-> float seconds.
``packing``
    SI values <-> standard ROS messages; every conversion happens here, once.

The user-facing contract is ``docs/interfaces.md``.
"""
